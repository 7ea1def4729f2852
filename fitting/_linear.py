"""The linear part of the model: exact non-negative least squares for (ra, rd, rs) at fixed h.

For fixed h the model image is `A(h) x` with the model's free linear coefficients `x`, so
`min_x>=0 |W^1/2 (A x - b)|^2` is a non-negative least-squares problem with at most 9
unknowns. It is solved exactly by enumerating the `2^n` sets of free variables: each set's
unconstrained solution of the normal equations is computed (in one batched solve), and the
feasible one with the least residual is the unique optimum (KKT). Coefficients that share no
colour channel do not interact (`channel_blocks`), so each group is enumerated alone: the rgb
model's nine are three groups of three. This is the inner solve of variable projection and
of the default start.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from diffphong.lighting import light_sum

from ._model import Model, Tied, specular_sum
from ._terms import LogBase, Terms, log_base


def products(cols: list, r) -> tuple[jax.Array, jax.Array]:
    """Per channel, every `sum_p cols_k cols_l` and `sum_p cols_k r`: `(3, K, K)`, `(3, K)`.

    One variadic reduction over the pixels, so XLA reads each column once for all the
    products (an einsum or a matmul of these skinny shapes runs 2-3 times slower on CPU).
    Columns of one channel `(1, P)` against `r` `(3, P)` (columns the same in every channel) give
    the Gram matrices once, `(1, K, K)`, in a reduction of their own.
    """
    k = len(cols)
    pairs = [(i, j) for i in range(k) for j in range(i, k)]
    products = [cols[i] * cols[j] for i, j in pairs]
    crosses = [x * r for x in cols]
    if crosses[0].shape == products[0].shape:
        sums = _sum_last(tuple(products + crosses))
    else:
        sums = _sum_last(tuple(products)) + _sum_last(tuple(crosses))
    gram = [[None] * k for _ in range(k)]
    for (i, j), total in zip(pairs, sums):
        gram[i][j] = gram[j][i] = total
    return jnp.stack([jnp.stack(row, -1) for row in gram], -2), jnp.stack(sums[len(pairs):], -1)


@jax.custom_jvp
def _sum_last(arrays: tuple) -> tuple:
    """Each array summed over its last axis, in one variadic reduction (one pass over them all)."""
    zeros = [jnp.zeros((), a.dtype) for a in arrays]
    return tuple(jax.lax.reduce(list(arrays), zeros, lambda a, b: [x + y for x, y in zip(a, b)], (arrays[0].ndim - 1,)))


@_sum_last.defjvp
def _sum_last_jvp(primals, tangents):
    # Linear: the tangent is the sum of the tangents. Plain sums there, which JAX can also
    # transpose (a variadic reduction with its own computation has no derivative rules).
    return _sum_last(*primals), tuple(jnp.sum(t, axis=-1) for t in tangents[0])


def _tie_with_h(model: Model) -> np.ndarray:
    """The tie matrix extended by h: `(10, n + 1)` (9 per-channel coefficients, then h); `(9, n)` without h."""
    t = model.tie_matrix(np.float64)
    if not model.has_h:
        return t
    out = np.zeros((10, t.shape[1] + 1))
    out[:9, :-1], out[9, -1] = t, 1
    return out


def assemble(model: Model, gram_c, grad_c):
    """Per-channel products of the columns (ambient, diffuse[, specular[, h]]) -> the model's `(G, g)`.

    `gram_c` `(3, K, K)`, `grad_c` `(3, K)` (`products`); with `K = 4` the fourth column is
    the h derivative, shared by every channel, and `G`, `g` gain h's row (`(n + 1, n + 1)`).
    """
    k = gram_c.shape[-1]
    if k < 3:  # no specular column: its coefficients are tied to nothing
        gram_c = jnp.pad(gram_c, ((0, 0), (0, 3 - k), (0, 3 - k)))
        grad_c = jnp.pad(grad_c, ((0, 0), (0, 3 - k)))
    eye = jnp.eye(3, dtype=gram_c.dtype)
    # Slots: (kind, channel) for the 9 coefficients, kind-major as the tie matrix; then h.
    gram = jnp.einsum("ckl,cd->kcld", gram_c[:, :3, :3], eye).reshape(9, 9)
    grad = grad_c[:, :3].T.reshape(9)
    if k == 4:
        cross = gram_c[:, :3, 3].T.reshape(9, 1)
        gram = jnp.block([[gram, cross], [cross.T, jnp.sum(gram_c[:, 3, 3]).reshape(1, 1)]])
        grad = jnp.append(grad, jnp.sum(grad_c[:, 3]))
    if isinstance(model, Tied):  # the ties are data (the family's program): the same products, traced
        t = model.tie.astype(gram.dtype)
        if k == 4:
            t = jnp.block([[t, jnp.zeros((9, 1), t.dtype)], [jnp.zeros((1, t.shape[1]), t.dtype), jnp.ones((1, 1), t.dtype)]])
        return t.T @ gram @ t, t.T @ grad
    t = _tie_with_h(model) if k == 4 else model.tie_matrix(np.float64)
    if t.shape[0] == t.shape[1] and np.array_equal(t, np.eye(len(t))):  # rgb: every slot its own parameter
        return gram, grad  # what the products with the identity give, without their kernels
    t = jnp.asarray(t, gram.dtype)
    return t.T @ gram @ t, t.T @ grad


def _columns(model: Model, terms: Terms, h, logb: LogBase | None = None) -> jax.Array:
    """Per-channel model columns `(3, 3, P)`: [(ambient, diffuse, specular), channel, p]."""
    if not model.has_h:
        spec = jnp.zeros_like(terms.ambient)
    elif logb is None:
        spec = specular_sum(terms, h)
    else:  # the same power as `specular_sum`, from a logarithm taken once for many h
        spec = light_sum(terms.coef, logb.power(h))
    return jnp.stack([terms.ambient, terms.diffuse, spec])


def normal_equations(model: Model, terms: Terms, target, weight, h, logb: LogBase | None = None):
    """`(G, g, c)`: `G = A^T W A` `(n, n)`, `g = A^T W b` `(n,)`, `c = b^T W b`; `target`, `weight` `(P, 3)`.

    One variadic pass over the pixels (`products`), 2.6x faster here than the einsums (tile by
    tile where `terms` are tiled: `Terms.over_rows`). `logb` (`log_base(terms)`, or `None`): given
    where one problem is solved at many h, the powers are taken from the terms' logarithm.
    """

    def one(t, target, weight):
        sqrt_w = jnp.sqrt(weight).T
        cols = _columns(model, t, h, None if logb is None else log_base(t))[: 3 if model.has_h else 2]
        return (), (*products([c * sqrt_w for c in cols], sqrt_w * target.T), jnp.sum(weight * target * target)), ()

    _, (gram_c, rhs_c, const), _ = terms.over_rows(one, target, weight)
    gram, rhs = assemble(model, gram_c, rhs_c)
    return gram, rhs, const


def _subsets(n: int) -> np.ndarray:
    return np.array(list(itertools.product([False, True], repeat=n)), dtype=bool)


def spd_solve(a, b):
    """`x` with `a x = b` for a batch of small symmetric positive definite `a` `(..., n, n)`, `b` `(..., n)`.

    Cholesky and the two triangular solves written out in plain JAX: unrolled up to n = 4
    (a few dozen ops), and one column (or row) per iteration of a `fori_loop` beyond (the
    n = 10 of an RGB model unrolled is ~1,000 HLO ops and 1.5 s of XLA compilation per
    copy). Not LAPACK: jaxlib 0.10's batched CPU LAPACK kernels split a batch over the
    intra-op thread pool and wait for it, and two of them in flight at once can take every
    thread of a 2-core pool and deadlock (seen here: two concurrent batched LU solves of
    these NNLS systems hung a fit forever). No reduction runs over the short axis (the
    rolled sums are dots). A matrix that is not positive definite to rounding gives a
    non-finite `x`, which `nnls` treats as infeasible.
    """
    return _spd_solve_unrolled(a, b) if a.shape[-1] <= 4 else _spd_solve_rolled(a, b)


def _spd_solve_unrolled(a, b):
    # Divisions by the factor's diagonal as products with its reciprocal square roots: one
    # expensive op per column instead of one per entry. XLA gives each expensive op with
    # several users a kernel of its own (~15 ms of compile each on the CPU).
    n = a.shape[-1]
    low = [[None] * n for _ in range(n)]
    inv = [None] * n  # 1 / L_jj
    for j in range(n):
        inv[j] = jax.lax.rsqrt(a[..., j, j] - sum(low[j][k] * low[j][k] for k in range(j)))
        for i in range(j + 1, n):
            low[i][j] = (a[..., i, j] - sum(low[i][k] * low[j][k] for k in range(j))) * inv[j]
    y = []
    for i in range(n):
        y.append((b[..., i] - sum(low[i][k] * y[k] for k in range(i))) * inv[i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) * inv[i]
    return jnp.stack(x, axis=-1)


def _spd_solve_rolled(a, b):
    a, b = jnp.asarray(a), jnp.asarray(b)
    n = a.shape[-1]
    idx = jnp.arange(n)
    dot = lambda m, v: jnp.einsum("...ik,...k->...i", m, v)  # noqa: E731

    def column(j, low):  # column j of the factor; columns >= j are still zero
        s = a[..., :, j] - dot(low, low[..., j, :])
        d = jnp.sqrt(s[..., j])[..., None]
        return low.at[..., :, j].set(jnp.where(idx > j, s / d, jnp.where(idx == j, d, 0)))

    low = jax.lax.fori_loop(0, n, column, jnp.zeros_like(a))
    diag = jnp.diagonal(low, axis1=-2, axis2=-1)

    def forward(i, y):  # y_i = (b_i - sum_k<i L_ik y_k) / L_ii; y_k = 0 for k >= i
        return y.at[..., i].set((b[..., i] - dot(low, y)[..., i]) / diag[..., i])

    def backward(k, x):  # x_i = (y_i - sum_k>i L_ki x_k) / L_ii, i = n-1 .. 0
        i = n - 1 - k
        return x.at[..., i].set((y[..., i] - dot(jnp.swapaxes(low, -1, -2), x)[..., i]) / diag[..., i])

    y = jax.lax.fori_loop(0, n, forward, jnp.zeros_like(b))
    return jax.lax.fori_loop(0, n, backward, jnp.zeros_like(b))


def channel_blocks(model: Model) -> tuple[tuple[int, ...], ...]:
    """The model's linear coefficients grouped so that no two groups share a colour channel.

    `J^T W J` couples two coefficients only through a channel both act on (the Gram matrix of
    the per-channel coefficients is channel-diagonal, `assemble`), so NNLS separates into one
    independent problem per group: `"rgb"`'s nine coefficients are three groups of three
    (ra, rd, rs of one channel), 3 x 8 subsets to enumerate instead of 512. A gray coefficient
    acts on every channel and joins everything into one group.
    """
    t = model.tie_matrix(np.float64)  # (9, n): rows (kind, channel), kind-major
    n = t.shape[1]
    channels = [frozenset(int(s) % 3 for s in np.flatnonzero(t[:, i])) for i in range(n)]
    groups: list[tuple[set, list]] = []  # (channels, coefficients); no two share a channel
    for i in range(n):
        chans, members = set(channels[i]), [i]
        for g in [g for g in groups if g[0] & chans]:  # every group this coefficient touches joins it
            groups.remove(g)
            chans, members = chans | g[0], members + g[1]
        groups.append((chans, sorted(members)))
    return tuple(sorted(tuple(g[1]) for g in groups))


def nnls(gram, rhs, const, allowed=None, blocks=None):
    """Exact NNLS from normal equations, over the variables `allowed` (a bool mask; default all). **Returns:** `(x, rss)`.

    `blocks` (`channel_blocks`): groups of variables with no Gram coupling between groups,
    each solved alone (the same optimum, with `2^size` subsets per group); default one group.
    """
    n = rhs.shape[0]
    blocks = (tuple(range(n)),) if blocks is None else blocks
    x, rss = jnp.zeros_like(rhs), const
    # Blocks of one size are solved as one batch (vmapped): one copy of the enumeration in the
    # program, not one per block (rgb's three blocks of three cost three times the compile).
    for size in sorted({len(b) for b in blocks}):
        idx = np.asarray([b for b in blocks if len(b) == size])  # (blocks, size)
        sub = None if allowed is None else allowed[idx]
        grams = gram[idx[:, :, None], idx[:, None, :]]
        xb, part = jax.vmap(_nnls_block, in_axes=(0, 0, None if sub is None else 0))(grams, rhs[idx], sub)
        x, rss = x.at[idx.reshape(-1)].set(xb.reshape(-1)), rss + jnp.sum(part)
    return x, rss


def _nnls_block(gram, rhs, allowed):
    """The best feasible subset's `x` and its `rss - const` (`x^T G x - 2 x^T g`), by enumeration."""
    n = rhs.shape[0]
    free = jnp.asarray(_subsets(n))  # (2^n, n)
    scale = jnp.maximum(jnp.diagonal(gram), jnp.finfo(gram.dtype).tiny)
    # A relative ridge of a few ulps keeps empty columns (e.g. no highlight) solvable.
    ridge = 16 * jnp.finfo(gram.dtype).eps * scale
    both = free[:, :, None] & free[:, None, :]
    g = jnp.where(both, gram[None] + jnp.diag(ridge)[None], 0) + jnp.where(free, 0, 1)[:, :, None] * jnp.eye(n, dtype=gram.dtype)[None]
    r = jnp.where(free, rhs[None], 0)
    x = spd_solve(g, r)
    part = -2 * x @ rhs + jnp.einsum("si,ij,sj->s", x, gram, x)
    feasible = jnp.all(x >= 0, axis=1) & jnp.all(jnp.isfinite(x), axis=1)
    if allowed is not None:
        feasible = feasible & ~jnp.any(free & ~allowed[None], axis=1)
    best = jnp.argmin(jnp.where(feasible, part, jnp.inf))
    return x[best], part[best]


def _solve_or_nan(a, b):
    try:
        return np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        return np.full_like(b, np.nan)


def diffuse_rss(model: Model, theta, jtj, grad, rss) -> float:
    """The least RSS with every rs = 0 (the best fit without a specular term, any h), on the host
    from the normal equations at a fitted `theta`: no pass over the pixels.

    The model is linear in its coefficients `x = theta[:n]`, so the coefficient block of the
    least-squares `J^T J` is `G = A^T W A` at any `theta`, `J^T r` gives `A^T W b = G x - g`,
    and the RSS gives `b^T W b = rss + x^T G x - 2 x^T g`. The diffuse coefficients' NNLS on
    those is enumerated as `nnls` does (per channel block, the same relative ridge), in NumPy:
    a handful of solves of at most 6 unknowns. `theta`, `jtj`, `grad`: host values.
    """
    n = model.num_linear
    theta, jtj, grad = (np.asarray(a, np.float64) for a in (theta, jtj, grad))
    x, gram = theta[:n], jtj[:n, :n]
    rhs = gram @ x - grad[:n]
    total = float(rss) + x @ gram @ x - 2 * x @ grad[:n]
    eps = np.finfo(np.float64).eps
    for block in channel_blocks(model):
        idx = np.asarray([i for i in block if not model.linear_names[i].startswith("rs")])
        g, c, k = gram[np.ix_(idx, idx)], rhs[idx], len(idx)
        free = _subsets(k)  # every subset at once, as `_nnls_block` (the empty one: x = 0)
        ridge = 16 * eps * np.maximum(np.diagonal(g), np.finfo(np.float64).tiny)
        systems = np.where(free[:, :, None] & free[:, None, :], g + np.diag(ridge), 0) + np.where(free, 0, 1)[:, :, None] * np.eye(k)
        with np.errstate(all="ignore"):
            try:
                x = np.linalg.solve(systems, np.where(free, c, 0)[..., None])[..., 0]
            except np.linalg.LinAlgError:  # a singular subset (an empty column): solved one by one
                x = np.stack([_solve_or_nan(a, b) for a, b in zip(systems, np.where(free, c, 0))])
            part = -2 * x @ c + np.einsum("si,ij,sj->s", x, g, x)
        feasible = np.all(np.isfinite(x) & (x >= 0), axis=1)
        total += float(np.min(part[feasible]))
    return float(total)


def solve_linear(model: Model, terms: Terms, target, weight, h, allowed=None, logb: LogBase | None = None):
    """The best non-negative linear coefficients `x(h)` `(n,)` (only `allowed` ones nonzero) and the residual sum of squares."""
    return nnls(*normal_equations(model, terms, target, weight, h, logb), allowed, channel_blocks(model))


GRID_ROWS = 2048
FINE = 0.125  # each refinement round's spacing, in units of the last one's (the grid's step first)
REFINE = 2  # refinement rounds after the grid's parabola
BRIGHT = 0.95  # a specular base at least this: a highlight row, which the start sample always scores


def start_sample(bright: np.ndarray, weight: np.ndarray, rows: int = GRID_ROWS):
    """The rows the start grid scores, for problems of more than `2 rows` rows (host arrays).

    `rows` rows evenly spaced and at most `rows / 4` highlight rows (`bright`
    `(P,)`: specular base >= `BRIGHT`, which decide h) that count (`weight` `(P, 3)`), evenly
    spaced among them. The start
    only has to land in the optimum's basin; the solve then uses every pixel.
    **Returns:** `(rows, used)`: row indices (int32) and whether each counts (the highlight
    slots past the last bright row repeat row 0 and do not), or `None` for small problems.
    """
    p = bright.shape[0]
    if p <= 2 * rows:
        return None
    strided = (np.arange(rows, dtype=np.int64) * p // rows).astype(np.int32)  # exactly `rows`: one program for all sizes
    extra = rows // 4
    highlight = np.flatnonzero(bright)
    counts = np.take(weight, highlight, axis=0) > 0
    highlight = highlight[counts[:, 0] | counts[:, 1] | counts[:, 2]]  # numpy reduces a short axis slowly
    if highlight.size > extra:  # evenly spaced over the highlight (its first rows are its top)
        highlight = highlight[np.arange(extra) * highlight.size // extra]
    pixels = np.zeros(strided.size + extra, np.int32)
    pixels[: strided.size], pixels[strided.size : strided.size + highlight.size] = strided, highlight
    used = np.arange(pixels.size) < strided.size + highlight.size
    return pixels, used


def _refined(hs: jax.Array, rss: jax.Array):
    """The minimum of the parabola in `log h` through the grid's best RSS and its two neighbours
    (the best grid h itself at either end of the grid). The grid is uniform in `log h`."""
    best = jnp.argmin(rss)
    inner = jnp.clip(best, 1, hs.shape[0] - 2)
    lo, mid, hi = rss[inner - 1], rss[inner], rss[inner + 1]
    curvature = lo - 2 * mid + hi
    step = jnp.log(hs[1] / hs[0])
    # At most half a grid step from the best point (where the parabola's vertex lies anyway
    # when the best point is the middle one; a flat or inverted triple is not refined).
    shift = jnp.where((best == inner) & (curvature > 0), 0.5 * (lo - hi) / jnp.where(curvature > 0, curvature, 1), 0)
    return hs[best] * jnp.exp(jnp.clip(shift, -0.5, 0.5) * step)


def grid_start(model: Model, terms: Terms, target, weight, grid: np.ndarray, rows=None):
    """The data-driven default start: the NNLS solution at the best `h` of a log grid, refined
    between grid points (`_refined`), scored on `rows` (`start_sample`'s; `None`: every row).

    `target`, `weight`: at `rows` already (`weight` zero where a sampled row does not count).
    """
    if not model.has_h:
        x, _ = solve_linear(model, terms, target, weight, jnp.asarray(1.0, target.dtype))
        return x
    terms = terms if rows is None else terms.take(rows)
    hs = jnp.asarray(grid, target.dtype)
    logb = log_base(terms)  # once, not once per h

    def scores(h):  # NNLS at each h of `h`, vmapped: 1.5x faster here than one h after another (lax.map)
        return jax.vmap(lambda a: solve_linear(model, terms, target, weight, a, logb=logb))(h)

    xs, rss = scores(hs)
    best = jnp.argmin(rss)
    # The parabola through grid points a step apart leaves h ~1% off. Each of REFINE rounds
    # scores three points FINE times the last round's spacing apart around the last vertex
    # (centred inside the grid's range, so that every h tried is one of the model's, h >= 1)
    # and takes the vertex of their parabola: ~1e-4 off after the first (noise-free), which
    # saves the solve a step. The rounds are one loop body: one copy of the NNLS in the program.
    offsets = jnp.asarray([-1.0, 0.0, 1.0], target.dtype)

    def round_(_, carry):
        h, delta, x_best, h_best, rss_best = carry
        centre = jnp.clip(h, hs[0] * jnp.exp(delta), hs[-1] * jnp.exp(-delta))
        points = jnp.clip(centre * jnp.exp(offsets * delta), hs[0], hs[-1])  # the ends' products round either way
        x, r = scores(points)
        i = jnp.argmin(r)
        better = r[i] < rss_best
        return (_refined(points, r), delta * FINE, jnp.where(better, x[i], x_best), jnp.where(better, points[i], h_best),
                jnp.where(better, r[i], rss_best))

    start = (_refined(hs, rss), FINE * jnp.log(hs[1] / hs[0]), xs[best], hs[best], rss[best])
    _, _, x, h, _ = jax.lax.fori_loop(0, REFINE, round_, start)
    return jnp.concatenate([x, h[None]])
