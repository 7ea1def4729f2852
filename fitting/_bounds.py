"""The rule that stops a solve once the fit has settled at a bound (rs = 0, h = 1).

`settled_at_bounds` is the rule, which `fitting._closed_form.ClosedFormLM` applies itself;
`StopAtBounds` adds it to optimistix's Gauss-Newton-family solvers.
"""

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import optimistix as optx


def settled_at_bounds(old, new, n: int, has_h: bool, specular: tuple, bound_tol, rtol, atol, active=None):
    """Whether a step from physical `old` to `new` leaves the fit settled with some parameter at its bound.

    Every parameter either moved by less than `atol + rtol |theta|` or is within `bound_tol`
    of its bound and still moving towards it, and at least one is at its bound. `active`
    (`(n,)` bool, traced; a family's program, `fitting._model.Tied`): only those coefficients
    count, the others are unused slots.
    """
    used = jnp.ones((n,), bool) if active is None else active[:n]
    scale = jnp.max(jnp.where(used, new[:n], 0))
    at_bound = used & (new[:n] <= bound_tol * scale) & (new[:n] <= old[:n])
    # Linear coefficients need only settle roughly: the finish solves them exactly (NNLS).
    settled = ~used | (jnp.abs(new[:n] - old[:n]) <= bound_tol * scale)
    if has_h:
        h_at_bound = (new[-1] - 1 <= bound_tol) & (new[-1] <= old[-1])
        # h has no effect once every specular coefficient (that the model uses) is at 0.
        spec = jnp.asarray(specular)
        no_effect = jnp.all(at_bound[spec] | ~used[spec])
        # Beside a coefficient still creeping to its bound, h drifts by a little each step
        # for as long as it creeps (softplus: a few per cent a step); `_polish` then
        # settles h with that coefficient held on the bound.
        creeping = jnp.any(at_bound)
        h_tol = atol + jnp.where(creeping, jnp.sqrt(rtol), rtol) * new[-1]
        h_settled = jnp.abs(new[-1] - old[-1]) <= h_tol
        at_bound = jnp.append(at_bound, h_at_bound)
        settled = jnp.append(settled, h_settled | no_effect)
    return jnp.any(at_bound) & jnp.all(settled | at_bound)


class StopAtBounds(optx.AbstractLeastSquaresSolver):
    """A Gauss-Newton-family solver that also stops when the fit has settled in physical units.

    optimistix tests convergence on the unconstrained `y`, but a parameter whose optimum is
    its bound (rs = 0, h = 1) sits at `y = -inf`: `y` keeps moving by O(1) per step while
    the parameter has long stopped mattering, and the solve runs to `max_steps`. This adds
    one rule: after an accepted step, stop when every parameter either moved by less than
    `atol + rtol |theta|` or is within `bound_tol` of its bound and still moving towards
    it. While a coefficient creeps to its bound, h counts as settled at `sqrt(rtol)`
    relative (it drifts with the creeping coefficient); `_solve` then puts such parameters
    exactly on the bound, `_polish` settles the others with them held there, and
    `diagnose` checks the result.
    """

    inner: optx.AbstractLeastSquaresSolver
    physical: Callable = eqx.field(static=True)
    num_linear: int = eqx.field(static=True)
    has_h: bool = eqx.field(static=True)
    specular: tuple = eqx.field(static=True)  # indices of the rs coefficients
    bound_tol: float
    rtol: float
    atol: float
    norm: Callable = eqx.field(static=True, default=optx.max_norm)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        return self.inner.init(fn, y, args, options, f_struct, aux_struct, tags)

    def step(self, fn, y, args, options, state, tags):
        y_new, new_state, aux = self.inner.step(fn, y, args, options, state, tags)
        stop = jnp.any(y_new != y) & settled_at_bounds(self.physical(y), self.physical(y_new), self.num_linear,
                                                       self.has_h, self.specular, self.bound_tol, self.rtol, self.atol)
        return y_new, eqx.tree_at(lambda s: s.terminate, new_state, new_state.terminate | stop), aux

    def terminate(self, fn, y, args, options, state, tags):
        return self.inner.terminate(fn, y, args, options, state, tags)

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.inner.postprocess(fn, y, aux, args, options, state, tags, result)
