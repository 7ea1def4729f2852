"""Fitting an albedo map (`diffphong.Albedo`): one colour per part, per vertex, or per texel, with the
uniform ra, rs and h (issue 27).

With `rd(x) = sum_j w_j(x) a_{k_j}` (`diffphong.lighting.albedo_weights`) the image is, per channel c,

    I_c(p) = A_c(p) ra_c + sum_j g_jc(p) a_{k_j c} + rs_c S_c(p; h),   g_jc = w_j D_c

(Gouraud with per-vertex colours: `g_jc = b_j D_c(v_j)`, the light of corner j; with `shadows=True`,
D and S carry each light's visibility, as the uniform fit's terms do), linear in
`x = (ra, a, rs)` for a fixed h, with at most 4 non-zeros a row besides ra and rs. The normal
equations of each channel, `(J^T W J + R) x = J^T W y`, are solved by block elimination: the map's
block `N_aa` is sparse (values couple only through the pixels they share) and the same for every
h, so it is factored once (scipy's sparse LU); ra's and rs's columns (every pixel) are eliminated
through their 2x2 Schur complement, which for a new h costs one more solve with the factors
(`Blocks`). `R` is a weak ridge prior on each value, `N(mean, PRIOR_SD^2)` with the template's mean
colour, weighed against the residuals' deviation s (`R = (s / PRIOR_SD)^2`; s floored at
`PRIOR_FLOOR` of the peak, then taken from a first fit's residuals): it decides only what the data
leave undetermined, and is then recentred on the last estimates (`RECENTRED` rounds of iterated
Tikhonov) so that it does not bias the values the data determine. h is found on
`[1, 1e4]` by the profiled residual `f(h) = min_x |r|^2`: a grid in log h brackets the minimum, then
the root of `f'(h) = 2 sum W r rs dS/dh` (exact at the linear optimum: the envelope theorem) by the
Illinois method.

A value is *determined* where its posterior variance is at most half its prior's (the ridge's):
a texel or vertex no counted pixel reads, or one read only in combinations the data cannot
separate, is reported in `albedo_determined = False` and its value and standard error are NaN,
never a fitted value. Standard errors are `s` times the square roots of the diagonal of
`(J^T W J + R)^-1`, with h marginalised (its column eliminated exactly: `_errors`), except ra's and rs's:
they couple to every value of the map, and the recentred prior leaves them the variance of the
estimator the rounds make (`_recentred_variance`; at 1% noise their 95% intervals covered 0.91 and
0.93 of 100 fits with the posterior's, 0.94 and 0.93 with it); the map block's
inverse diagonal is exact (a solve per value) where the map has at most `DENSE_LIMIT` values, and
otherwise probed (`Blocks.block_diagonal`: values coloured so that no two within `PROBE_REACH`
steps of shared pixels share a colour, one solve per colour), the globals' low-rank part exact. Measured (Spot at 128², a 16² texture, 513 values determined): the
probed standard errors' median ratio to the exact ones is 1.000, 90% lie within 5%, all within
0.70-1.23 (with a reach of 2: 0-12).
"""

import time

import jax.numpy as jnp
import numpy as np

import diffphong as dp
from diffphong import jit
from diffphong.lighting import albedo_weights as weights, front_facing, light_terms, vertex_geometry

from ._lights import _rows_of
from ._problem import build_problem
from ._result import DEFAULT_TOLERANCE, FitResult, _goodness
from ._verdict import misfit_message

PRIOR_SD = 1.0  # the ridge prior's deviation of an albedo value (a reflectance lies in [0, 1])
PRIOR_FLOOR = 1e-4  # of the peak: the least residual deviation the ridge's weight assumes (noise-free targets)
DENSE_LIMIT = 2000
H_RANGE = (1.0, 1e4)
H_GRID = 13  # log-spaced h of the bracketing grid
H_STEPS = 60
PROBE_REACH = 6  # probing's colours: values within this many steps (shared pixels) of each other differ
RECENTRED = 3  # rounds of the prior recentred on the last estimates
CONFOUNDED = 1e-6  # the least fraction of a global parameter's information left beside the map


@jit(filter=True)
def _albedo_rows(scenes, sizes, face, local, view_of, diffuse, albedo, options: dp.RenderOptions):
    """`(k, g)` `(J, P)`, `(J, 3, P)` of the map for every row: each view's rows at their own fragments (`_terms_at`'s layout)."""
    k_out, g_out = None, None
    for v, scene in enumerate(scenes):
        mine = view_of == v
        f = jnp.where(mine, face, 0)
        bary, lam, _ = dp.lighting.pixel_fragments(scene, f, local, sizes[v])
        b = lam if options.interpolation == "screen" else bary
        if options.shading == "flat" and albedo.kind != "texture":  # flat shading reads rd at the face's centroid
            b = jnp.full_like(b, 1 / 3)
        k, w = weights(albedo, scene.mesh.faces, f, b)
        if albedo.kind == "vertices" and options.shading == "gouraud":
            # Corner j's colour is lit at its vertex: g_j = b_j D(v_j).
            front = _vertex_light(scene, options, False)
            lit = [jnp.take(front, k[j], axis=1) for j in range(k.shape[0])]  # (3, P) per corner
            if options.two_sided:  # faces seen from behind are lit with the flipped normals
                back, facing = _vertex_light(scene, options, True), front_facing(scene)[f][None]
                lit = [jnp.where(facing, x, jnp.take(back, k[j], axis=1)) for j, x in enumerate(lit)]
            g = w[:, None] * jnp.stack(lit)
        else:
            g = w[:, None] * diffuse[None]
        k_out = k if k_out is None else jnp.where(mine[None], k, k_out)
        g_out = g if g_out is None else jnp.where(mine[None, None], g, g_out)
    return k_out, jnp.where((view_of >= 0)[None, None], g_out, 0)


def _vertex_light(scene, options, flip: bool):
    """D at the vertices `(3, V)` (the diffuse light Gouraud interpolates)."""
    n_dot_l, base, weight = vertex_geometry(scene, options, flip=flip)
    return light_terms(n_dot_l, base, scene.lights.intensity, 1.0, weight)[0]


class Blocks:
    """The normal equations `N x = b` of each channel split at the map: its block `N_aa` (sparse, the same for
    every h, factored once), the ambient column and the specular column of the current h (module docstring).

    Host arrays: `k` `(J, P)`, `g` `(J, 3, P)`, `ambient`, `w` (the weights), `y` `(3, P)`, `coef` `(Js, 3, P)`,
    `log` `(Js, P)`; `ridge` `(K, 3)` and `mean` `(K, 3)` the prior's weight and centre.
    """

    def __init__(self, rows: dict, size: int, ridge: np.ndarray, mean: np.ndarray):
        from scipy.sparse import coo_matrix
        from scipy.sparse.linalg import splu

        self.__dict__.update(rows)
        self.size, self.ridge, self.mean = size, ridge, mean
        k, g, w = self.k, self.g, self.w
        self.lu, self.n_ra, self.u_ra = [], [], []
        rows_, cols = np.repeat(k, k.shape[0], axis=0).ravel(), np.tile(k, (k.shape[0], 1)).ravel()
        for c in range(3):
            vals = (g[:, None, c] * g[None, :, c] * w[c]).ravel()
            n = coo_matrix((vals, (rows_, cols)), shape=(size, size)).tocsc()
            n = n + coo_matrix((ridge[:, c], (np.arange(size), np.arange(size))), shape=(size, size)).tocsc()
            lu = splu(n.tocsc())
            self.lu.append(lu)
            self.n_ra.append(self.scatter(c, self.ambient[c]))
            self.u_ra.append(lu.solve(self.n_ra[c]))
        self.recentre(mean)

    def recentre(self, mean: np.ndarray) -> None:
        """The prior's centre `(K, 3)`: only the right-hand side changes (the factors stay)."""
        self.mean = mean
        self.x_b = [self.lu[c].solve(self.scatter(c, self.y[c]) + self.ridge[:, c] * mean[:, c]) for c in range(3)]

    def scatter(self, c: int, column: np.ndarray) -> np.ndarray:
        """`J_a^T W column` `(K,)` for channel c: the map's part of the normal equations' right side."""
        out = np.zeros(self.size)
        for j in range(self.k.shape[0]):
            out += np.bincount(self.k[j], self.g[j, c] * self.w[c] * column, minlength=self.size)
        return out

    def gather(self, a: np.ndarray) -> np.ndarray:
        """`J_a a` `(3, P)` for the values `a` `(K, 3)`."""
        return sum(self.g[j] * a[self.k[j]].T for j in range(self.k.shape[0]))

    def specular(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        power = np.exp(h * self.log)
        return np.einsum("jcp,jp->cp", self.coef, power), np.einsum("jcp,jp->cp", self.coef, power * self.log)

    def at(self, h: float) -> dict:
        """Everything of this h: the specular column, `u_rs = N_aa^-1 N_a,rs` and the globals' Schur complement
        `G` `(3, 2, 2)` (ra, rs) per channel."""
        spec, dspec = self.specular(h)
        n_rs = [self.scatter(c, spec[c]) for c in range(3)]
        u_rs = [self.lu[c].solve(n_rs[c]) for c in range(3)]
        schur = np.empty((3, 2, 2))
        for c in range(3):
            a2, as_, s2 = (float(np.sum(self.w[c] * p * q)) for p, q in
                           ((self.ambient[c], self.ambient[c]), (self.ambient[c], spec[c]), (spec[c], spec[c])))
            cross = np.array([[self.n_ra[c] @ self.u_ra[c], self.n_ra[c] @ u_rs[c]],
                              [n_rs[c] @ self.u_ra[c], n_rs[c] @ u_rs[c]]])
            schur[c] = np.array([[a2, as_], [as_, s2]]) - cross
        return dict(h=h, spec=spec, dspec=dspec, n_rs=n_rs, u_rs=u_rs, schur=schur)

    def inverse(self, state: dict, c: int, b_ra: float, y_a: np.ndarray, b_rs: float) -> tuple:
        """`N^-1 (b_ra, b_a, b_rs)` for channel c by block elimination, from `y_a = N_aa^-1 b_a`."""
        g = _pinv2(state["schur"][c]) @ np.array([b_ra - self.n_ra[c] @ y_a, b_rs - state["n_rs"][c] @ y_a])
        return g[0], y_a - self.u_ra[c] * g[0] - state["u_rs"][c] * g[1], g[1]

    def solve(self, h: float) -> tuple:
        """The linear part at h: `(x, f, df, r, state)`: x = (ra, a, rs), the profiled `f(h)` (residual plus prior),
        its derivative (the envelope theorem), the residual rows `(3, P)`."""
        state = self.at(h)
        spec = state["spec"]
        ra, a, rs = np.zeros(3), np.zeros((self.size, 3)), np.zeros(3)
        for c in range(3):
            ra[c], a[:, c], rs[c] = self.inverse(state, c, float(np.sum(self.w[c] * self.ambient[c] * self.y[c])),
                                                 self.x_b[c], float(np.sum(self.w[c] * spec[c] * self.y[c])))
        r = self.ambient * ra[:, None] + self.gather(a) + spec * rs[:, None] - self.y
        wr = self.w * r
        f = float(np.sum(wr * r) + np.sum(self.ridge * (a - self.mean) ** 2))
        df = float(2 * np.sum(wr * state["dspec"] * rs[:, None]))
        return (ra, a, rs), f, df, r, state

    def block_diagonal(self, c: int, probed: bool) -> np.ndarray:
        """diag(N_aa^-1) `(K,)` of channel c: exact (every unit vector), or probed (`_colours`). It depends on the
        factors alone, so it is kept: the recentred rounds ask again."""
        cache = self.__dict__.setdefault("_diagonal", {})
        if (c, probed) not in cache:
            if not probed:
                cache[c, probed] = np.diag(self.lu[c].solve(np.eye(self.size)))
            else:
                if "_colours" not in self.__dict__:
                    self._colours = _colours(self.k, self.size)
                colours = self._colours
                probes = (colours[:, None] == np.arange(colours.max() + 1)[None]).astype(np.float64)
                cache[c, probed] = np.sum(self.lu[c].solve(probes) * probes, axis=1)
        return cache[c, probed]


def _pinv2(m: np.ndarray) -> np.ndarray:
    """The inverse of a 2x2 Schur complement `(ra, rs)`, with a column that is (numerically) zero left out: no
    ambient light in a channel, or no highlight (every specular base below 1 at a large h underflows)."""
    keep = np.diag(m) > 1e-14 * max(float(np.max(np.abs(m))), 1e-300)
    out = np.zeros((2, 2))
    if keep.all():
        return np.linalg.inv(m)
    if keep.any():
        i = int(np.flatnonzero(keep)[0])
        out[i, i] = 1 / m[i, i]
    return out


def _recentred_variance(blocks: Blocks, state: dict, c: int, which: int, rounds: int) -> float:
    """The variance (over s^2) of channel c's ra (`which` 0) or rs (1) as the prior recentred `rounds` times
    estimates it. Each round solves `x' = N^-1 (b + R x)`, so the estimate is `M b` with
    `M = sum_{i <= rounds} (N^-1 R)^i N^-1` and its variance `e^T M A M^T e` (A = J^T W J, the data's part),
    which grows with the rounds from the single solve's `e^T N^-1 A N^-1 e` towards the unregularised
    `e^T A^-1 e`, past the posterior's `e^T N^-1 e`: the globals couple to every value of the map, and the
    recentred prior no longer holds them. Approximations: every round is taken at the final h (the rounds
    ran at the h before the last search, within 1% of it), and h's marginalisation (`_result`) adds the
    single solve's `z^2 / schur`."""
    unit = np.zeros(2)
    unit[which] = 1.0
    v = blocks.inverse(state, c, unit[0], np.zeros(blocks.size), unit[1])
    u = list(v)
    for _ in range(rounds):
        v = blocks.inverse(state, c, 0.0, blocks.lu[c].solve(blocks.ridge[:, c] * v[1]), 0.0)
        u = [a + b for a, b in zip(u, v)]
    ju = (blocks.ambient[c] * u[0] + sum(blocks.g[j, c] * u[1][blocks.k[j]] for j in range(blocks.k.shape[0]))
          + state["spec"][c] * u[2])
    return float(np.sum(blocks.w[c] * ju * ju))


def _errors(blocks: Blocks, state: dict, x, probed: bool, rounds: int = 0) -> dict:
    """diag(N^-1) of ra, the values and rs per channel (ra's and rs's as `rounds` recentrings leave them:
    `_recentred_variance`), the fraction of ra's and rs's information the map leaves them, h's Schur
    complement and `z = N^-1 J^T W g_h` (h's column), for the standard errors."""
    ra_d, a_d, rs_d, left_ra, left_rs = (np.zeros(3) for _ in range(5))
    absent = np.zeros((2, 3), bool)  # a column with no information at all: no ambient light, no highlight
    a_d = np.zeros((blocks.size, 3))
    z = (np.zeros(3), np.zeros((blocks.size, 3)), np.zeros(3))
    gh = state["dspec"] * x[2][:, None]
    own = float(np.sum(blocks.w * gh * gh))
    bz = 0.0
    for c in range(3):
        s_inv = _pinv2(state["schur"][c])
        u = np.stack([blocks.u_ra[c], state["u_rs"][c]], 1)  # (K, 2)
        a_d[:, c] = blocks.block_diagonal(c, probed) + np.einsum("ki,ij,kj->k", u, s_inv, u)
        ra_d[c], rs_d[c] = s_inv[0, 0], s_inv[1, 1]
        if rounds:
            ra_d[c], rs_d[c] = (_recentred_variance(blocks, state, c, i, rounds) if s_inv[i, i] > 0 else 0.0
                                for i in (0, 1))
        a2 = float(np.sum(blocks.w[c] * blocks.ambient[c] ** 2))
        s2 = float(np.sum(blocks.w[c] * state["spec"][c] ** 2))
        absent[:, c] = a2 <= 0, s2 <= 0
        with np.errstate(divide="ignore", invalid="ignore"):  # a column left out: nothing left of it (0)
            left_ra[c], left_rs[c] = (1 / (a2 * s_inv[0, 0]) if s_inv[0, 0] > 0 else 0.0,
                                      1 / (s2 * s_inv[1, 1]) if s_inv[1, 1] > 0 else 0.0)
        b = (float(np.sum(blocks.w[c] * blocks.ambient[c] * gh[c])), blocks.scatter(c, gh[c]),
             float(np.sum(blocks.w[c] * state["spec"][c] * gh[c])))
        zc = blocks.inverse(state, c, b[0], blocks.lu[c].solve(b[1]), b[2])
        z[0][c], z[1][:, c], z[2][c] = zc
        bz += b[0] * zc[0] + b[1] @ zc[1] + b[2] * zc[2]
    schur = own - bz
    return dict(diag=(ra_d, a_d, rs_d), left=(left_ra, left_rs, schur / own if own > 0 else 0.0), z=z, schur=schur,
                absent=absent)


def _colours(k: np.ndarray, size: int, reach: int = PROBE_REACH) -> np.ndarray:
    """A colour per value `(K,)`, greedily: values within `reach` steps of each other (a step: sharing a
    counted pixel) differ."""
    from scipy.sparse import coo_matrix, identity

    rows = np.repeat(k, k.shape[0], axis=0).ravel()
    cols = np.tile(k, (k.shape[0], 1)).ravel()
    step = (coo_matrix((np.ones(rows.size, bool), (rows, cols)), shape=(size, size)).tocsr() + identity(size, bool, "csr"))
    near = step
    for _ in range(reach - 1):
        near = (near @ step).astype(bool)
    near = near.tocsr()
    colour = np.full(size, -1)
    for v in range(size):
        taken = colour[near.indices[near.indptr[v]:near.indptr[v + 1]]]
        free = np.flatnonzero(np.bincount(taken[taken >= 0], minlength=taken.size + 1) == 0)
        colour[v] = free[0]
    return colour


def _h_search(blocks: Blocks, around: float | None = None):
    """h minimising the profiled residual on `H_RANGE` (module docstring), or from a grid of 5 within 1% of
    `around`; returns `(h, x, r, state, evaluations)`."""
    cache = {}

    def at(t):
        if t not in cache:
            x, f, df, r, state = blocks.solve(float(np.exp(t)))
            cache[t] = (x, f, df * np.exp(t), r, state)  # the derivative in t = log h
        return cache[t]

    if around is None:
        ts = np.linspace(np.log(H_RANGE[0]), np.log(H_RANGE[1]), H_GRID)
    else:
        t0 = np.log(around)
        ts = np.unique(np.clip(np.linspace(t0 - 0.01, t0 + 0.01, 5), np.log(H_RANGE[0]), np.log(H_RANGE[1])))
    fs = [at(float(t))[1] for t in ts]
    i = int(np.argmin(fs))
    if around is not None and i in (0, len(ts) - 1) and len(ts) > 1:  # the minimum left the window: search it all
        ts = np.linspace(np.log(H_RANGE[0]), np.log(H_RANGE[1]), H_GRID)
        fs = [at(float(t))[1] for t in ts]
        i = int(np.argmin(fs))
    lo, hi = float(ts[max(i - 1, 0)]), float(ts[min(i + 1, len(ts) - 1)])
    if i == 0 and at(lo)[2] >= 0:
        best = lo
    elif i == len(ts) - 1 and at(hi)[2] <= 0:
        best = hi
    else:
        mid = float(ts[i])
        lo, hi = (mid, hi) if at(mid)[2] < 0 else (lo, mid)
        glo, ghi = at(lo)[2], at(hi)[2]
        side, t = 0, mid
        for _ in range(H_STEPS):  # Illinois (regula falsi) on f'(t) = 0
            if not (glo < 0 < ghi):
                break
            t = (lo * ghi - hi * glo) / (ghi - glo)
            g = at(t)[2]
            if g == 0 or hi - lo < 1e-13 * max(1.0, abs(t)):
                break
            if g < 0:
                lo, glo = t, g
                ghi = ghi / 2 if side == -1 else ghi
                side = -1
            else:
                hi, ghi = t, g
                glo = glo / 2 if side == 1 else glo
                side = 1
        best = min((t for t in cache if lo - 1e-12 <= t <= hi + 1e-12), key=lambda t: cache[t][1], default=mid)
    x, _, _, r, state = cache[best]
    return float(np.exp(best)), x, r, state, len(cache)


def fit_albedo(targets, scenes, albedo: dp.Albedo, *, shading, specular, geometry: dict, options: dict) -> FitResult:
    """The albedo map's values with the uniform ra, rs and h (module docstring); a `FitResult` whose `albedo`
    is the fitted map, `albedo_stderr` `(K, 3)` and `albedo_determined` `(K,)`."""
    t0 = time.perf_counter()  # what it does not take was refused before (fitting._fit._check_albedo_fit)
    scene_list = list(scenes) if isinstance(scenes, (list, tuple)) else [scenes]
    for s in scene_list:
        albedo.check(s.mesh.vertices.shape[0], s.mesh.faces.shape[0])
    render = dp.RenderOptions(shading, specular, geometry["interpolation"], geometry["two_sided"], geometry["shadows"])
    problem = build_problem(targets, scenes, shading=shading, specular=specular, **geometry)
    dtype = problem.target.dtype
    _, (scenes_, sizes, face, local, view_of, _) = _rows_of(problem)
    terms = problem.terms
    template = albedo.with_values(albedo.values.astype(dtype))
    k, g = _albedo_rows(scenes_, sizes, face, local, view_of, terms.diffuse, template, render)
    n = sum(v.pixels.size for v in problem.views)  # the counted rows (the padding past them is zero)
    host = dict(k=np.asarray(k)[:, :n], g=np.asarray(g, np.float64)[..., :n],
                ambient=np.asarray(terms.ambient, np.float64)[:, :n], w=np.asarray(problem.weight, np.float64)[:n].T,
                y=np.asarray(problem.target, np.float64)[:n].T, coef=np.asarray(terms.coef, np.float64)[..., :n],
                log=np.asarray(terms.log, np.float64)[:, :n])
    given = np.asarray(albedo.values, np.float64)  # a template's NaN (a fit's undetermined values) are left out
    centre = np.nanmean(given, 0) if np.isfinite(given).any(axis=1).any() else np.full(3, 0.5)
    # Only the values some counted row reads enter the solve (a view sees a fraction of a texture): the
    # others are not determined, and are put back as such.
    read = np.zeros(albedo.size, bool)
    read[host["k"][host["g"].any(axis=1)]] = True
    size = int(read.sum())
    host["k"] = (np.cumsum(read) - 1).clip(0)[host["k"]]  # a row's zero-weight reads may point anywhere
    host["read"] = read
    mean = np.broadcast_to(np.where(np.isfinite(centre), centre, 0.5) / problem.scale, (size, 3))
    setup = time.perf_counter() - t0
    t1 = time.perf_counter()
    # The ridge is a prior N(mean, PRIOR_SD^2) on each value: its weight (s / PRIOR_SD)^2 in the normal
    # equations, with s the residual deviation; first at the floor, then (where the residuals say the
    # noise is larger) again at the s that fit leaves.
    s = PRIOR_FLOOR * problem.peak / problem.scale

    def weight(s):
        return np.full((size, 3), (s / (PRIOR_SD / problem.scale)) ** 2)

    blocks = Blocks(host, size, weight(s), mean)
    h, x, r, state, evaluations = _h_search(blocks)
    measured = _deviation(host, r, size)
    if measured > s:  # the prior weighed by the residuals' own deviation
        s = measured
        blocks = Blocks(host, size, weight(s), mean)
        h, x, r, state, more = _h_search(blocks, around=h)  # searched whole again where the window's edge wins
        evaluations += more
    # Which values the data determine (posterior variance at most half the prior's), and their standard
    # errors, at this h with this prior; then the prior recentred on the last estimates (iterated
    # Tikhonov: each round shrinks what the prior pulled a value by, by the prior's share of its
    # information), so that it biases no value the data decide.
    errors = _errors(blocks, state, x, probed=size > DENSE_LIMIT)
    determined = np.all(errors["diag"][1] <= 0.5 / weight(s), axis=1)
    rounds = RECENTRED if determined.any() else 0
    for _ in range(rounds):  # at this h (one solve each), which is searched again after the last
        blocks.recentre(x[1])
        x, _, _, r, state = blocks.solve(h)
    if rounds:
        h, x, r, state, more = _h_search(blocks, around=h)
        evaluations += rounds + more
        errors = _errors(blocks, state, x, probed=size > DENSE_LIMIT, rounds=rounds)  # at the answer's h and estimates
    t2 = time.perf_counter()
    compiling = dp.compile_wall_seconds(t1, t2)
    fitted = (blocks.ambient * x[0][:, None] + blocks.gather(x[1]) + state["spec"] * x[2][:, None]).T

    def whole(values, fill=np.nan):  # the read values' rows back at their places in the map
        out = np.full((albedo.size,) + values.shape[1:], fill, values.dtype)
        out[read] = values
        return out

    x = (x[0], whole(x[1]), x[2])
    errors["diag"] = (errors["diag"][0], whole(errors["diag"][1]), errors["diag"][2])
    errors["z"] = (errors["z"][0], whole(errors["z"][1], 0.0), errors["z"][2])
    determined = whole(determined, False)
    return _result(problem, albedo, h, x, r, fitted, dict(errors, s=s, determined=determined), evaluations, options,
                   render, dict(setup_seconds=setup, compile_seconds=compiling, run_seconds=t2 - t1 - compiling))


def _deviation(rows: dict, r: np.ndarray, size: int) -> float:
    """The residuals' deviation in the solve's units, over the residuals that count less the parameters (ra, rs,
    h and the `size` values the rows read); 0 where fewer than a tenth of the residuals are left over (the
    residuals then cannot tell the noise)."""
    m = int(np.sum(rows["w"] > 0))
    dof = m - 3 * size - 7
    return float(np.sqrt(np.sum(rows["w"] * r * r) / dof)) if dof >= 0.1 * m else 0.0


def _result(problem, albedo, h, x, r, fitted, errors, evaluations, options, render, times) -> FitResult:
    scale = problem.scale
    n_rows = fitted.shape[0]
    w2 = np.asarray(problem.weight, np.float64)[:n_rows].T
    rss, m = float(np.sum(w2 * r * r)), problem.num_residuals
    ra, a, rs = x
    # The posterior covariance s^2 (J^T W J + (s / PRIOR_SD)^2 I)^-1, with the s the prior was weighed by.
    s, diag, z, schur, left, determined = (errors[k] for k in ("s", "diag", "z", "schur", "left", "determined"))
    s2 = s * s
    absent = errors["absent"]
    missing = {f"ra_{c}": "no ambient light in this channel: ra does not change the image"
               for c, gone in zip("rgb", absent[0]) if gone}
    missing |= {f"rs_{c}": "no highlight: rs does not change the image" for c, gone in zip("rgb", absent[1]) if gone}
    confounded = [f"{n}_{c}" for n, frac in (("ra", left[0]), ("rs", left[1])) for c, f in zip("rgb", frac)
                  if not f >= CONFOUNDED and f"{n}_{c}" not in missing]
    h_identified = schur > 0 and left[2] >= CONFOUNDED and np.all(np.abs(rs) > 0)
    marg = [v + (zv**2 / schur if h_identified else 0) for v, zv in zip(diag, z)]  # h marginalised
    se = [np.sqrt(np.maximum(v, 0) * s2) * scale for v in marg]
    se_h = float(np.sqrt(s2 / schur)) if h_identified else float("inf")
    fitted_values = np.where(determined[:, None], a * scale, np.nan)
    fitted_se = np.where(determined[:, None], se[1], np.nan)
    fitted = fitted * scale
    stats = _goodness(fitted, problem, eps=problem.resolution(0.0), robust=False,
                      tolerance=options.get("tolerance", DEFAULT_TOLERANCE)) if np.isfinite(rss) else {}
    names = [f"ra_{c}" for c in "rgb"] + [f"rs_{c}" for c in "rgb"] + ["h"]
    params = dict(zip(names, [*(ra * scale), *(rs * scale), h]))
    stderr = dict(zip(names, [*se[0], *se[2], se_h]))
    reasons = {n: "confounded with the albedo map: its values can take this column's place (less than"
                  f" {CONFOUNDED:g} of its information is left once they are fitted)" for n in confounded}
    reasons |= missing
    if not h_identified:
        reasons["h"] = reasons.get("rs_r") or "rs ~ 0: h does not change the image"
    for n in reasons:
        stderr[n] = float("inf")
    identifiable = {n: n not in reasons for n in names}
    success, message = True, ""
    if confounded:
        why = (" (Gouraud shading lights per-vertex colours at the vertices, as it does the highlight: the colours"
               " absorb it)" if albedo.kind == "vertices" and render.shading == "gouraud" else "")
        success, message = False, f"{', '.join(confounded)} not identifiable beside the albedo map{why}"
    if not determined.any():
        success, message = False, "no value of the albedo map is determined by the counted pixels"
    warnings: tuple = ()
    cfg = dict(model="albedo", albedo=albedo.kind, albedo_size=albedo.size, h_evaluations=evaluations,
               shading=render.shading, specular=render.specular, interpolation=render.interpolation,
               two_sided=render.two_sided, shadows=render.shadows, determined=int(determined.sum()))
    if stats.get("explained") is False:
        warnings = (misfit_message(stats, "rgb", cfg),)
        success, message = False, warnings[0]
    material = dp.Material(np.maximum(ra * scale, 0), albedo.with_values(np.where(determined[:, None], np.maximum(a * scale, 0),
                                                                                   np.nanmean(fitted_values, 0) if determined.any() else 0.0)),
                           np.maximum(rs * scale, 0), min(max(h, 1.0), H_RANGE[1]))
    return FitResult(
        material=material, params=params, stderr=stderr, success=success, message=message,
        num_steps=evaluations, loss=float(0.5 * rss * scale**2), rmse=float(np.sqrt(rss / max(m, 1)) * scale),
        num_residuals=m, correlation=np.where(np.eye(len(names)) > 0, 1.0, np.nan), condition_number=float("nan"),
        identifiable=identifiable, reasons=reasons,
        masked_saturated=sum(v.saturated for v in problem.views),
        masked_nonfinite=sum(v.nonfinite for v in problem.views),
        masked_edges=sum(v.edges for v in problem.views),
        model="albedo", solver="sparse-lu", options=cfg, **times, warnings=warnings,
        albedo=albedo.with_values(fitted_values), albedo_stderr=fitted_se, albedo_determined=determined,
        **stats, _views=tuple(v for v in problem.views), _fitted=fitted,
    )
