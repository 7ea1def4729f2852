"""The linear part of the model: exact non-negative least squares for (ra, rd, rs) at fixed h.

For fixed h the model image is `A(h) x` with the model's free linear coefficients `x`, so
`min_x>=0 |W^1/2 (A x - b)|^2` is a non-negative least-squares problem with at most 9
unknowns. It is solved exactly by enumerating the `2^n` sets of free variables: each set's
unconstrained solution of the normal equations is computed (in one batched solve), and the
feasible one with the least residual is the unique optimum (KKT). This is the inner solve
of variable projection and of the default start.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from ._model import Model, specular_sum
from ._terms import Terms


def _columns(model: Model, terms: Terms, h) -> jax.Array:
    """Per-channel model columns `(3, 3, P)`: [(ambient, diffuse, specular), channel, p]."""
    spec = specular_sum(terms, h) if model.has_h else jnp.zeros_like(terms.ambient)
    return jnp.stack([terms.ambient, terms.diffuse, spec])


def normal_equations(model: Model, terms: Terms, target, weight, h):
    """`(G, g, c)`: `G = A^T W A` `(n, n)`, `g = A^T W b` `(n,)`, `c = b^T W b`; `target`, `weight` `(P, 3)`."""
    cols = _columns(model, terms, h)
    gram9 = jnp.einsum("pc,kcp,lcp->ckl", weight, cols, cols)  # block c of the 9x9 Gram
    rhs9 = jnp.einsum("pc,kcp,pc->ck", weight, cols, target)
    # Reorder the per-channel blocks to the coefficient order (ra_rgb, rd_rgb, rs_rgb).
    eye = jnp.eye(3, dtype=gram9.dtype)
    gram = jnp.einsum("ckl,cd->kcld", gram9, eye).reshape(9, 9)
    rhs = rhs9.T.reshape(9)
    t = jnp.asarray(model.tie_matrix(np.float64), gram.dtype)
    return t.T @ gram @ t, t.T @ rhs, jnp.sum(weight * target * target)


def _subsets(n: int) -> np.ndarray:
    return np.array(list(itertools.product([False, True], repeat=n)), dtype=bool)


def spd_solve(a, b):
    """`x` with `a x = b` for a batch of small symmetric positive definite `a` `(..., n, n)`, `b` `(..., n)`.

    Cholesky written out for the `n <= 10` of a material model, in plain JAX. Not LAPACK: jaxlib
    0.10's batched CPU LAPACK kernels split a batch over the intra-op thread pool and wait for
    it, and two of them in flight at once can take every thread of a 2-core pool and deadlock
    (seen here: two concurrent batched LU solves of these NNLS systems hung a fit forever). A
    matrix that is not positive definite to rounding gives a non-finite `x`, which `nnls`
    treats as infeasible.
    """
    n = a.shape[-1]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        d = jnp.sqrt(a[..., j, j] - sum(low[j][k] * low[j][k] for k in range(j)))
        low[j][j] = d
        for i in range(j + 1, n):
            low[i][j] = (a[..., i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / d
    y = []
    for i in range(n):
        y.append((b[..., i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) / low[i][i]
    return jnp.stack(x, axis=-1)


def nnls(gram, rhs, const):
    """Exact NNLS from normal equations. **Returns:** `(x, rss)`."""
    n = rhs.shape[0]
    free = jnp.asarray(_subsets(n))  # (2^n, n)
    scale = jnp.maximum(jnp.diagonal(gram), jnp.finfo(gram.dtype).tiny)
    # A relative ridge of a few ulps keeps empty columns (e.g. no highlight) solvable.
    ridge = 16 * jnp.finfo(gram.dtype).eps * scale
    both = free[:, :, None] & free[:, None, :]
    g = jnp.where(both, gram[None] + jnp.diag(ridge)[None], 0) + jnp.where(free, 0, 1)[:, :, None] * jnp.eye(n, dtype=gram.dtype)[None]
    r = jnp.where(free, rhs[None], 0)
    x = spd_solve(g, r)
    rss = const - 2 * x @ rhs + jnp.einsum("si,ij,sj->s", x, gram, x)
    feasible = jnp.all(x >= 0, axis=1) & jnp.all(jnp.isfinite(x), axis=1)
    best = jnp.argmin(jnp.where(feasible, rss, jnp.inf))
    return x[best], rss[best]


def solve_linear(model: Model, terms: Terms, target, weight, h):
    """The best non-negative linear coefficients `x(h)` `(n,)` and the residual sum of squares."""
    return nnls(*normal_equations(model, terms, target, weight, h))


def grid_start(model: Model, terms: Terms, target, weight, grid: np.ndarray):
    """The data-driven default start: the NNLS solution at the best `h` of a log grid."""
    if not model.has_h:
        x, _ = solve_linear(model, terms, target, weight, jnp.asarray(1.0, target.dtype))
        return x
    hs = jnp.asarray(grid, target.dtype)
    xs, rss = jax.lax.map(lambda h: solve_linear(model, terms, target, weight, h), hs)
    best = jnp.argmin(rss)
    return jnp.concatenate([xs[best], hs[best][None]])
