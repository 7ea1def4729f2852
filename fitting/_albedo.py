"""Fitting an albedo map (`diffphong.Albedo`): one colour per part, per vertex, or per texel, with the
uniform ra, rs and h (issue 27).

With `rd(x) = sum_j w_j(x) a_{k_j}` (`diffphong._albedo.weights`) the image is, per channel c,

    I_c(p) = A_c(p) ra_c + sum_j g_jc(p) a_{k_j c} + rs_c S_c(p; h),   g_jc = w_j D_c

(Gouraud with per-vertex colours: `g_jc = b_j D_c(v_j)`, the light of corner j), linear in
`x = (ra, a, rs)` for a fixed h, with at most 4 non-zeros a row besides ra and rs. For each h
the fit solves the weighted normal equations `(J^T W J + R) x = J^T W y` matrix-free by
Jacobi-preconditioned conjugate gradients (each channel its own system), where `R` is a weak ridge prior on each
value: `N(mean, PRIOR_SD^2)` with the template's mean colour, weighed against the residuals'
deviation s (`R = (s / PRIOR_SD)^2`; s floored at `PRIOR_FLOOR` of the peak, and taken from a first
fit's residuals): it decides only what the data leave undetermined. h is found on `[1, 1e4]` by the profiled
residual `f(h) = min_x |r|^2`: a grid in log h brackets the minimum, then the root of
`f'(h) = 2 sum W r rs dS/dh` (exact at the linear optimum: the envelope theorem) by the Illinois
method, each step one warm-started solve.

A value is *determined* where its posterior variance is at most half its prior's (the ridge's):
a texel or vertex no counted pixel reads, or one read only in combinations the data cannot
separate, is reported in `albedo_determined = False` and its value and standard error are NaN,
never a fitted value. Standard errors are `s` times the square roots of the diagonal of
`(J^T W J + R)^-1`, with h marginalised (its column eliminated exactly: `fitting._albedo._errors`);
the diagonal is computed exactly from the dense matrix where the map has at most `DENSE_LIMIT`
values, and otherwise estimated by probing (`_probe`: values coloured so that no two within
`PROBE_REACH` steps of shared pixels share a colour, one solve of the map's block per colour, and
the globals' part exactly). Measured (Spot at 128², a 16² texture, 513 values determined): the
probed standard errors' median ratio to the exact ones is 1.000, 90% lie within 5%, all within
0.70-1.23 (with a reach of 2: 0-12).
"""

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
from diffphong import jit
from diffphong._albedo import weights
from diffphong.lighting import front_facing, light_terms, vertex_geometry

from ._problem import FitError, _rasterized, _row_layout, build_problem
from ._result import DEFAULT_TOLERANCE, FitResult, _goodness
from ._verdict import misfit_message

PRIOR_SD = 1.0  # the ridge prior's deviation of an albedo value (a reflectance lies in [0, 1])
PRIOR_FLOOR = 1e-4  # of the peak: the least residual deviation the ridge's weight assumes (noise-free targets)
DENSE_LIMIT = 2000
H_RANGE = (1.0, 1e4)
H_GRID = 13  # log-spaced h of the bracketing grid
H_STEPS = 60
PROBE_REACH = 6  # probing's colours: values within this many steps (shared pixels) of each other differ
CONFOUNDED = 1e-6  # the least fraction of a global parameter's information left beside the map
CG_STEPS = 20000


class Design(eqx.Module):
    """The rows of the problem: per channel, `A` `(3, P)`, the albedo's `(k, g)` `(J, P)` and `(J, 3, P)`, the
    specular terms `coef` `(Js, 3, P)`, `log` `(Js, P)`, and `sqrt_w`, `y` `(3, P)`."""

    ambient: jax.Array
    k: jax.Array
    g: jax.Array
    coef: jax.Array
    log: jax.Array
    sqrt_w: jax.Array
    y: jax.Array
    size: int = eqx.field(static=True)


@jit(filter=True)
def _albedo_rows(scenes, sizes, face, local, view_of, diffuse, albedo, options: dp.RenderOptions):
    """`(k, g)` of `Design` for every row: each view's rows at their own fragments (`_terms_at`'s layout)."""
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
            light = _vertex_light(scene, options, False)
            if options.two_sided:
                light = jnp.where(front_facing(scene)[f][None, None], light, _vertex_light(scene, options, True))
            g = w[:, None] * jnp.stack([jnp.take(light[j] if light.ndim == 3 else light, k[j], axis=1)
                                        for j in range(k.shape[0])])
        else:
            g = w[:, None] * diffuse[None]
        k_out = k if k_out is None else jnp.where(mine[None], k, k_out)
        g_out = g if g_out is None else jnp.where(mine[None, None], g, g_out)
    return k_out, jnp.where((view_of >= 0)[None, None], g_out, 0)


def _vertex_light(scene, options, flip: bool):
    """D at the vertices `(3, V)` (the diffuse light Gouraud interpolates)."""
    n_dot_l, base, weight = vertex_geometry(scene, options, flip=flip)
    return light_terms(n_dot_l, base, scene.lights.intensity, 1.0, weight)[0]


def _specular(d: Design, h):
    power = jnp.exp(h * d.log)
    return jnp.einsum("jcp,jp->cp", d.coef, power), jnp.einsum("jcp,jp->cp", d.coef, power * d.log)


def _forward(d: Design, x, spec):
    """`J x` `(3, P)`: x = (ra (3,), a (K, 3), rs (3,))."""
    ra, a, rs = x
    out = d.ambient * ra[:, None] + spec * rs[:, None]
    for j in range(d.k.shape[0]):
        out = out + d.g[j] * jnp.take(a, d.k[j], axis=0).T
    return out


def _adjoint(d: Design, r, spec):
    """`J^T r` for `r` `(3, P)`: the same pytree as x."""
    a = jnp.zeros((d.size, 3), r.dtype)
    for j in range(d.k.shape[0]):
        a = a.at[d.k[j]].add((d.g[j] * r).T)
    return jnp.sum(d.ambient * r, axis=1), a, jnp.sum(spec * r, axis=1)


def _information(d: Design, spec):
    """The diagonal of `J^T W J`, as x."""
    w2 = d.sqrt_w**2
    a = jnp.zeros((d.size, 3), w2.dtype)
    for j in range(d.k.shape[0]):
        a = a.at[d.k[j]].add((d.g[j] ** 2 * w2).T)
    return jnp.sum(d.ambient**2 * w2, axis=1), a, jnp.sum(spec**2 * w2, axis=1)


def _normal_mv(d: Design, spec, ridge):
    """`x -> (J^T W J + R) x`."""
    w2 = d.sqrt_w**2

    def mv(x):
        ra, a, rs = _adjoint(d, w2 * _forward(d, x, spec), spec)
        return ra, a + ridge * x[1], rs

    return mv


def _channel_dot(p, q):
    """Per channel `(3,)`: the channels' systems are independent (ra_c, a_c, rs_c)."""
    return p[0] * q[0] + jnp.sum(p[1] * q[1], axis=0) + p[2] * q[2]


def _cg_solve(d: Design, spec, ridge, rhs, x0, rtol, block: bool = False):
    """`(J^T W J + R) x = rhs` by conjugate gradients, Jacobi-preconditioned, each channel with its own step
    lengths; until every channel's residual is at most `rtol` of its right-hand side (or `CG_STEPS`).
    `block`: the map's block alone (ra and rs held at 0; give them 0 in `rhs` and `x0`)."""
    full = _normal_mv(d, spec, ridge)
    ra, a, rs = _information(d, spec)
    inv = (1 / jnp.maximum(ra, 1e-300), 1 / (a + ridge), 1 / jnp.maximum(rs, 1e-300))
    if block:
        def mv(x):
            return x[0], full((jnp.zeros_like(x[0]), x[1], jnp.zeros_like(x[2])))[1], x[2]

        inv = (jnp.ones_like(inv[0]), inv[1], jnp.ones_like(inv[2]))
    else:
        mv = full

    def scale(c, x):  # x's channels scaled by c (3,)
        return c * x[0], c[None] * x[1], c * x[2]

    def add(x, y):
        return jax.tree.map(jnp.add, x, y)

    r = jax.tree.map(jnp.subtract, rhs, mv(x0))
    z = jax.tree.map(jnp.multiply, inv, r)
    goal = rtol**2 * _channel_dot(rhs, rhs)

    def cond(state):
        _, r, _, _, _, i = state
        return (i < CG_STEPS) & jnp.any(_channel_dot(r, r) > goal)

    def body(state):
        x, r, z, p, rz, i = state
        q = mv(p)
        pq = _channel_dot(p, q)
        live = (pq > 0) & (_channel_dot(r, r) > goal)
        alpha = jnp.where(live, rz / jnp.where(live, pq, 1), 0)
        x, r = add(x, scale(alpha, p)), add(r, scale(-alpha, q))
        z = jax.tree.map(jnp.multiply, inv, r)
        rz_new = _channel_dot(r, z)
        beta = jnp.where(live, rz_new / jnp.where(rz > 0, rz, 1), 0)
        return x, r, z, add(z, scale(beta, p)), rz_new, i + 1

    rz = _channel_dot(r, z)
    x, *_, steps = jax.lax.while_loop(cond, body, (x0, r, z, z, rz, jnp.int32(0)))
    return x, steps


@jit
def _solve_at(d: Design, h, ridge, mean, x0, rtol):
    """The linear part at h: `x`, the profiled `f(h) = |r|^2 + ridge terms`, `f'(h)`, the residual rows and CG steps."""
    spec, dspec = _specular(d, h)
    ra, a, rs = _adjoint(d, d.sqrt_w**2 * d.y, spec)
    x, steps = _cg_solve(d, spec, ridge, (ra, a + ridge * mean[None], rs), x0, rtol)
    r = _forward(d, x, spec) - d.y
    wr = d.sqrt_w**2 * r
    f = jnp.sum(wr * r) + jnp.sum(ridge * (x[1] - mean[None]) ** 2)
    df = 2 * jnp.sum(wr * dspec * x[2][:, None])
    return x, f, df, r, steps


@jit
def _h_column(d: Design, h, ridge, x, rtol):
    """h's column `g_h = rs dS/dh` `(3, P)`, `z = N^-1 J^T W g_h` and the fraction of its information the other
    columns leave, `(g_h^T W g_h - b^T z) / g_h^T W g_h` (its Schur complement, relative)."""
    spec, dspec = _specular(d, h)
    gh = dspec * x[2][:, None]
    b = _adjoint(d, d.sqrt_w**2 * gh, spec)
    z, _ = _cg_solve(d, spec, ridge, b, jax.tree.map(jnp.zeros_like, b), rtol)
    own = jnp.sum(d.sqrt_w**2 * gh * gh)
    schur = own - sum(jnp.sum(p * q) for p, q in zip(jax.tree.leaves(b), jax.tree.leaves(z)))
    return z, schur / own


@jit
def _dense_normal(d: Design, h, ridge):
    """The normal matrix `J^T W J + R` per channel, `(3, K + 2, K + 2)` (columns: ra, the values, rs)."""
    spec, _ = _specular(d, h)
    w2 = d.sqrt_w**2
    n = d.size + 2
    cols = [jnp.zeros_like(d.k[0])] + [d.k[j] + 1 for j in range(d.k.shape[0])] + [jnp.full_like(d.k[0], n - 1)]
    vals = [d.ambient] + [d.g[j] for j in range(d.k.shape[0])] + [spec]  # (3, P) each
    out = jnp.zeros((3, n, n), w2.dtype)
    for p, cp in zip(vals, cols):
        for q, cq in zip(vals, cols):
            out = out.at[:, cp, cq].add(p * q * w2)
    diag = jnp.arange(1, n - 1)
    return out.at[:, diag, diag].add(ridge)


@jit
def _probe(d: Design, h, ridge, probes, rtol):
    """diag(N^-1) `(ra (3,), values (K, 3), rs (3,))` by probing: the map's block `N_aa^-1` from
    `sum_c e_c * N_aa^-1 e_c` over the probe vectors `e_c` (the values of colour c: exact where no two values
    of a colour interact), and the globals' low-rank part exactly, `diag(U S^-1 U^T)` with
    `U = N_aa^-1 N_ag` (ra's and rs's columns) and `S = N_gg - N_ga U` per channel."""
    spec, _ = _specular(d, h)
    dtype = spec.dtype
    zero = (jnp.zeros(3, dtype), jnp.zeros((d.size, 3), dtype), jnp.zeros(3, dtype))
    mv = _normal_mv(d, spec, ridge)

    def block_solve(a):
        return _cg_solve(d, spec, ridge, (zero[0], a, zero[2]), zero, rtol, block=True)[0][1]

    def one(mask):
        e = jnp.broadcast_to(mask[:, None], (d.size, 3)).astype(dtype)
        return block_solve(e) * e

    values = jnp.sum(jax.lax.map(one, probes), axis=0)
    ones = jnp.ones(3, dtype)
    columns = [mv((ones, zero[1], zero[2])), mv((zero[0], zero[1], ones))]  # N e_ra, N e_rs (all channels)
    u = [block_solve(c[1]) for c in columns]  # (K, 3) each
    # S (3, 2, 2): N_gg - N_ga U; N_gg from the columns' global parts.
    ngg = jnp.stack([jnp.stack([columns[i][0], columns[i][2]], -1) for i in range(2)], -1)  # (3, 2(row), 2(col))
    nga_u = jnp.stack([jnp.stack([mv((zero[0], u[i], zero[2]))[0], mv((zero[0], u[i], zero[2]))[2]], -1)
                       for i in range(2)], -1)
    s_inv = jnp.linalg.inv(ngg - nga_u)  # (3, 2, 2)
    uu = jnp.stack(u, -1)  # (K, 3, 2)
    values = values + jnp.einsum("kci,cij,kcj->kc", uu, s_inv, uu)
    return s_inv[:, 0, 0], values, s_inv[:, 1, 1]


def _colours(k: np.ndarray, size: int, reach: int = PROBE_REACH) -> np.ndarray:
    """A colour per value `(K,)`, greedily: values within `reach` steps of each other (a step: sharing a
    counted pixel) differ."""
    pairs = np.unique(np.concatenate([np.stack([k[a], k[b]], 1) for a in range(len(k)) for b in range(len(k)) if a != b]),
                      axis=0)
    start = np.searchsorted(pairs[:, 0], np.arange(size + 1))
    colour = np.full(size, -1)
    for v in range(size):
        near, frontier = {v}, [v]
        for _ in range(reach):
            frontier = [u for w in frontier for u in pairs[start[w]:start[w + 1], 1].tolist() if u not in near]
            near.update(frontier)
        taken = set(colour[list(near)].tolist())
        c = 0
        while c in taken:
            c += 1
        colour[v] = c
    return colour


def _diagonal(d: Design, h, ridge, k_host: np.ndarray, rtol) -> tuple[np.ndarray, ...]:
    """diag(N^-1) as `(ra (3,), values (K, 3), rs (3,))`: exact (dense) or probed (module docstring)."""
    if d.size <= DENSE_LIMIT:
        n = np.asarray(_dense_normal(d, h, ridge), np.float64)
        inv = np.stack([np.diag(_pinv_spd(n[c])) for c in range(3)])  # (3, K + 2)
        return inv[:, 0], inv[:, 1:-1].T, inv[:, -1]
    colour = _colours(k_host, d.size)
    probes = np.stack([colour == c for c in range(colour.max() + 1)])
    out = _probe(d, h, ridge, jnp.asarray(probes), rtol)
    return tuple(np.asarray(x, np.float64) for x in out)


def _pinv_spd(m: np.ndarray) -> np.ndarray:
    """The inverse of a symmetric positive semi-definite matrix, by its eigendecomposition (inf where singular)."""
    scale = np.sqrt(np.maximum(np.diag(m), 1e-300))
    w, v = np.linalg.eigh(m / np.outer(scale, scale))
    w = np.where(w > w[-1] * 1e-15, w, np.nan)
    return (v / w) @ v.T / np.outer(scale, scale)


def _h_search(d: Design, ridge, mean, x0, rtol, around: float | None = None):
    """h minimising the profiled residual on `H_RANGE` (module docstring), or from a grid of 5 within 1% of
    `around`; returns `(h, x, r, evaluations)`."""
    cache = {}

    def at(t):
        if t not in cache:
            x_start = min(cache.items(), key=lambda kv: abs(kv[0] - t))[1][0] if cache else x0
            x, f, df, r, _ = _solve_at(d, np.exp(t), ridge, mean, x_start, rtol)
            cache[t] = (x, float(f), float(df) * np.exp(t), r)  # the derivative in t = log h
        return cache[t]

    if around is None:
        ts = np.linspace(np.log(H_RANGE[0]), np.log(H_RANGE[1]), H_GRID)
    else:
        t0 = np.log(around)
        ts = np.clip(np.linspace(t0 - 0.01, t0 + 0.01, 5), np.log(H_RANGE[0]), np.log(H_RANGE[1]))
        ts = np.unique(ts)
    fs = [at(float(t))[1] for t in ts]
    i = int(np.argmin(fs))
    lo, hi = float(ts[max(i - 1, 0)]), float(ts[min(i + 1, len(ts) - 1)])
    glo, ghi = at(lo)[2], at(hi)[2]
    if i == 0 and at(lo)[2] >= 0:
        best = lo
    elif i == len(ts) - 1 and at(hi)[2] <= 0:
        best = hi
    else:
        if glo > 0 or ghi < 0:  # the minimum at a grid point whose neighbours do not bracket f' = 0: split there
            mid = float(ts[i])
            lo, glo = (mid, at(mid)[2]) if at(mid)[2] < 0 else (lo, glo)
            hi, ghi = (mid, at(mid)[2]) if at(mid)[2] > 0 else (hi, ghi)
        side = 0
        for _ in range(H_STEPS):  # Illinois (regula falsi) on f'(t) = 0
            t = (lo * ghi - hi * glo) / (ghi - glo) if ghi != glo else (lo + hi) / 2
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
        best = min((t for t in cache if lo - 1e-12 <= t <= hi + 1e-12), key=lambda t: cache[t][1], default=t)
    x, _, _, r = cache[best]
    return float(np.exp(best)), x, r, len(cache)


def fit_albedo(targets, scenes, albedo: dp.Albedo, *, shading, specular, geometry: dict, options: dict) -> FitResult:
    """The albedo map's values with the uniform ra, rs and h (module docstring); a `FitResult` whose `albedo`
    is the fitted map, `albedo_stderr` `(K, 3)` and `albedo_determined` `(K,)`."""
    t0 = time.perf_counter()
    if not isinstance(albedo, dp.Albedo):
        raise FitError(f"albedo must be a diffphong.Albedo (its layout: parts, vertices or texture), got {type(albedo).__name__}")
    if albedo.ambient:
        raise FitError("fitting an albedo map with the ambient tied to it (ambient=True) is not built yet;"
                       " fit with ambient=False (a uniform ra)")
    if geometry.get("shadows"):
        raise FitError("fitting an albedo map with cast shadows is not built yet: shadows=False")
    if "auto" in (shading, specular):
        raise FitError("fitting an albedo map takes a known shading and specular (not 'auto')")
    if options.get("loss", "l2") != "l2":
        raise FitError("fitting an albedo map is a least-squares fit: loss='l2'")
    scene_list = list(scenes) if isinstance(scenes, (list, tuple)) else [scenes]
    for s in scene_list:
        albedo.check(s.mesh.vertices.shape[0], s.mesh.faces.shape[0])
    render = dp.RenderOptions(shading, specular, geometry["interpolation"], geometry["two_sided"], False)
    problem = build_problem(targets, scenes, shading=shading, specular=specular, **geometry)
    dtype = problem.target.dtype
    rasters = [_rasterized(v.scene) for v in problem.views]
    local, view_of = _row_layout(problem.views, problem.rows)
    face = np.zeros_like(local)
    for v, r in enumerate(rasters):
        mine = view_of == v
        face[mine] = r.face_id.reshape(-1)[local[mine]]
    terms = problem.terms
    template = albedo.with_values(albedo.values.astype(dtype))
    k, g = _albedo_rows(tuple(r.scene for r in rasters), np.stack([r.size for r in rasters]), face, local, view_of,
                        terms.diffuse, template, render)
    d = Design(terms.ambient, k, g, terms.coef, terms.log, jnp.sqrt(problem.weight).T, problem.target.T, albedo.size)
    values = np.asarray(albedo.values, np.float64)
    mean = jnp.asarray(values.mean(0) / problem.scale, dtype)
    from ._fit import solve_rtol

    rtol = dtype.type(max(solve_rtol("lm", options.get("rtol"), dtype) ** 2, 10 * float(jnp.finfo(dtype).eps)))
    x0 = (jnp.zeros(3, dtype), jnp.broadcast_to(mean, (albedo.size, 3)), jnp.zeros(3, dtype))
    setup = time.perf_counter() - t0
    t1 = time.perf_counter()
    # The ridge is a prior N(mean, PRIOR_SD^2) on each value: its weight (s / PRIOR_SD)^2 in the normal
    # equations, with s the residual deviation; first at the floor, then (where the residuals say the
    # noise is larger) again at the s that fit leaves.
    s = PRIOR_FLOOR * problem.peak / problem.scale
    ridge = dtype.type((s / (PRIOR_SD / problem.scale)) ** 2)
    h, x, r, evaluations = _h_search(d, ridge, mean, x0, rtol)
    measured = _deviation(problem, np.asarray(r), albedo.size)
    if measured > 2 * s:
        s = measured
        ridge = dtype.type((s / (PRIOR_SD / problem.scale)) ** 2)
        h, x, r, more = _h_search(d, ridge, mean, x, rtol)
        evaluations += more
    # Which values the data determine (posterior variance at most half the prior's), and their standard
    # errors, at this h with this prior; then the determined values without the prior (the ridge stays on
    # the others only), so that the prior biases no value it does not decide.
    hd = jnp.asarray(h, dtype)
    diag = _diagonal(d, hd, ridge, np.asarray(k), rtol)
    z, left = _h_column(d, hd, ridge, x, rtol)
    info = [np.asarray(v, np.float64) for v in _information(d, _specular(d, hd)[0])]
    # What the other columns leave of ra's, rs's and h's information (1 / the variance inflation).
    left = (1 / (info[0] * diag[0]), 1 / (info[2] * diag[2]), float(left))
    schur = float(jnp.sum(d.sqrt_w**2 * (_specular(d, hd)[1] * x[2][:, None]) ** 2)) * left[2]
    determined = np.all(diag[1] <= 0.5 / float(ridge), axis=1)
    h, x, r, more = _h_search(d, jnp.asarray(np.where(determined[:, None], 0.0, float(ridge)), dtype), mean, x, rtol,
                              around=h)
    evaluations += more
    t2 = time.perf_counter()
    compiling = dp.compile_wall_seconds(t1, t2)
    return _result(problem, albedo, d, h, x, np.asarray(r), (s, diag, z, schur, left, determined), evaluations, options,
                   render, dict(setup_seconds=setup, compile_seconds=compiling, run_seconds=t2 - t1 - compiling))


def _deviation(problem, r: np.ndarray, size: int) -> float:
    """The residuals' deviation in the solve's units, over the residuals that count less the parameters."""
    w2 = np.asarray(problem.weight, np.float64).T
    return float(np.sqrt(np.sum(w2 * r * r) / max(problem.num_residuals - 3 * size - 7, 1)))


def _result(problem, albedo, d, h, x, r, errors, evaluations, options, render, times) -> FitResult:
    scale = problem.scale
    w2 = np.asarray(problem.weight, np.float64).T
    rss, m = float(np.sum(w2 * r * r)), problem.num_residuals
    ra, a, rs = (np.asarray(v, np.float64) for v in x)
    # The posterior covariance s^2 (J^T W J + (s / PRIOR_SD)^2 I)^-1, with the s the prior was weighed by.
    s, diag, z, schur, left, determined = errors
    z = [np.asarray(v, np.float64) for v in z]
    s2 = s * s
    confounded = [f"{n}_{c}" for n, frac in (("ra", left[0]), ("rs", left[1])) for c, f in zip("rgb", frac)
                  if not f >= CONFOUNDED]
    h_identified = schur > 0 and left[2] >= CONFOUNDED and np.all(np.abs(rs) > 0)
    marg = [v + (zv**2 / schur if h_identified else 0) for v, zv in zip(diag, z)]  # h marginalised
    se = [np.sqrt(np.maximum(v, 0) * s2) * scale for v in marg]
    se_h = float(np.sqrt(s2 / schur)) if h_identified else float("inf")
    fitted_values = np.where(determined[:, None], a * scale, np.nan)
    fitted_se = np.where(determined[:, None], se[1], np.nan)
    fitted = (np.asarray(_forward(d, x, _specular(d, jnp.asarray(h, problem.target.dtype))[0]), np.float64).T * scale)
    n_rows = sum(v.pixels.size for v in problem.views)
    stats = _goodness(fitted[:n_rows], problem, eps=problem.resolution(0.0), robust=False,
                      tolerance=options.get("tolerance", DEFAULT_TOLERANCE)) if np.isfinite(rss) else {}
    names = [f"ra_{c}" for c in "rgb"] + [f"rs_{c}" for c in "rgb"] + ["h"]
    params = dict(zip(names, [*(ra * scale), *(rs * scale), h]))
    stderr = dict(zip(names, [*se[0], *se[2], se_h]))
    reasons = {n: "confounded with the albedo map: its values can take this column's place (less than"
                  f" {CONFOUNDED:g} of its information is left once they are fitted)" for n in confounded}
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
               two_sided=render.two_sided, shadows=False, determined=int(determined.sum()))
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
        model="albedo", solver="cg", options=cfg, **times, warnings=warnings,
        albedo=albedo.with_values(fitted_values), albedo_stderr=fitted_se, albedo_determined=determined,
        **stats, _views=tuple(v for v in problem.views), _fitted=fitted[:n_rows],
    )
