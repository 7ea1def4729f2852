"""The fit's residual and Gauss-Newton normal equations in one closed-form pass, and the LM solver on them.

The model image is linear in the coefficients (ra, rd, rs) and has one nonlinear parameter:

    I_cp = A_cp ra_c + D_cp rd_c + rs_c S_cp(h),   S_cp(h) = sum_j C_jcp exp(h L_jp),   L = ln B

so its Jacobian columns are A, D, S and rs dS/dh = rs sum_j C_j L_j exp(h L_j): with `L`
computed once per solve, one exponential per term and pixel gives the residual and every
column. `normal_equations` contracts them straight into `J^T J` and `J^T r` (k x k and k,
k <= 10) without materialising the m x k Jacobian, and `ClosedFormLM` is a
Levenberg-Marquardt solver for optimistix that steps on those normal equations: one pass
over the pixels per iteration, where optimistix's own LM linearises the residual, builds
the damped operator and materialises its normal matrix through lineax (about six passes).
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

from diffphong.lighting import light_sum

from ._bounds import settled_at_bounds
from ._linear import assemble, products, spd_solve
from ._model import Model, Tied, softplus, softplus_inverse
from ._terms import LogBase, Terms, log_base


def model_image_parts(model: Model, terms: Terms, logb: LogBase, theta):
    """`(c, power, spec, image)` at physical `theta`: the per-channel coefficients `(3, 3)` (rows
    ra, rd, rs), `B^h` `(J, P)` (None without h), `S(h)` and the model image `(3, P)` (`S` zeros
    without h). The exponentials of one pass over the pixels, without the Jacobian's products.
    Untiled: `model_image_of` is the pass over a problem's rows."""
    c = model.coefficients(theta[: model.num_linear])
    if model.has_h:
        power = logb.power(theta[-1])
        spec = light_sum(terms.coef, power)
    else:
        power, spec = None, jnp.zeros_like(terms.diffuse)
    image = terms.ambient * c[0][:, None] + terms.diffuse * c[1][:, None] + spec * c[2][:, None]
    return c, power, spec, image


def model_image_of(model: Model, terms: Terms, theta):
    """The model image `(3, P)` at physical `theta`, over the tiles of `terms` that hold rows."""

    def one(t):
        return (model_image_parts(model, t, log_base(t), theta)[3],), (), ()

    return terms.untile(terms.over_rows(one)[0][0])


def evaluate(model: Model, terms: Terms, target, sqrt_w, theta, robust: Callable | None = None, *,
             image: bool = True):
    """The residual and its normal equations at physical parameters `theta`, in one pass (tile by
    tile over the rows that hold data, where `terms` are tiled: `Terms.over_rows`).

    **Arguments:** `target`, `sqrt_w`: `(P, 3)`; `sqrt_w=None`: every
    row counts with weight 1 or is zero padding (terms and target zero: a zero residual), so no
    weight is applied; `robust`: an element-wise map of the weighted residuals (the robust loss,
    `None` for least squares); `image`: whether to return the model image.

    **Returns:** `(r, gram, grad, image, peak)`: the (robust) weighted residuals `(3, P)`
    (channels first; tile-major where `terms` are tiled: `Terms.untile` makes them `(3, P)`),
    `J^T J` `(k, k)` and `J^T r` `(k,)` with `J = dr/dtheta`, the model
    image `(3, P)` (`None` without `image`) and the largest `S(h)` of a counted value (0 without h).
    """

    def one(t, target, sqrt_w):
        c, power, spec, img = model_image_parts(model, t, log_base(t), theta)
        if model.has_h:
            kinds = [t.ambient, t.diffuse, spec, light_sum(t.coef, power * t.log) * c[2][:, None]]
        else:
            kinds = [t.ambient, t.diffuse]
        w = None if sqrt_w is None else sqrt_w.T
        r = img - target.T if w is None else w * (img - target.T)
        # Padding rows have zero terms, so S there is 0 <= every counted S.
        peak = jnp.max(spec if w is None else jnp.where(w > 0, spec, 0))
        if robust is not None:
            r, slope = jax.jvp(robust, (r,), (jnp.ones_like(r),))  # element-wise: the diagonal of its derivative
            w = slope if w is None else w * slope
        cols = kinds if w is None else [x * w for x in kinds]  # the Jacobian's per-channel columns
        if terms.tiles is not None:
            # Materialised once for the tile's products and its write into the residual buffer
            # (else XLA computes it again inside the write's fusion: ~1.3x the pass here).
            r = jax.lax.optimization_barrier(r)
        return (r, img) if image else (r,), products(cols, r), (peak,)

    rows, sums, (peak,) = terms.over_rows(one, target, sqrt_w)
    gram, grad = assemble(model, *sums)
    return rows[0], gram, grad, terms.untile(rows[1]) if image else None, peak


class _State(eqx.Module):
    residual: jax.Array  # at the current (accepted) y
    gram: jax.Array
    grad: jax.Array
    aux: Any  # `normal`'s fourth output at the current y
    loss: jax.Array
    damping: jax.Array  # Marquardt's mu: the step solves (G + mu diag G) d = -g
    growth: jax.Array  # Nielsen's nu: mu's factor on the next rejection
    steps: jax.Array
    terminate: jax.Array
    result: optx.RESULTS


class ClosedFormLM(optx.AbstractLeastSquaresSolver):
    """Levenberg-Marquardt on normal equations a function gives in closed form.

    `normal(y, args) -> (residual, J^T J, J^T r, aux)` (the residual a pytree, as `fn`'s;
    `aux` any pytree, kept with the others at the accepted point: the final state's
    `aux` is that of the answer, so the caller reads it without another pass). Each
    step solves `(J^T J + mu D) d = -J^T r` with `D` the diagonal of `J^T J` (Marquardt's
    scaling, floored so a column with no effect gets a tiny damping, not none) by a written-
    out Cholesky, evaluates the trial point once, and accepts it when the loss falls by at
    least 1e-4 of the decrease the quadratic model predicts; mu follows Nielsen's rule (x
    max(1/3, 1 - (2 rho - 1)^3) on acceptance, x nu with nu doubling on rejection).

    It stops as optimistix's Gauss-Newton solvers do: after an accepted step, when every
    `y` and every residual changed by less than `atol + rtol |value|` (`optimistix.max_norm`);
    also when the undamped Gauss-Newton step from the current point is that small in `y`
    (stationary), when the loss that step could gain is below 16 ulps of the loss (with
    noise, the gradient's own rounding keeps the step above the tolerance), or when mu passes
    1e16 (no step lowers the loss). A stationary point is known before its step's trial, which
    is then not evaluated (the last step costs no pass over the pixels). All of these report
    success: `fitting._result.diagnose`
    then checks the answer is a minimum (KKT). With `physical` given (`y -> theta`),
    `fitting._bounds`' rule stops it once the parameters settle at a bound (rs = 0, h = 1).
    """

    rtol: float
    atol: float
    normal: Callable = eqx.field(static=True)
    physical: Callable | None = eqx.field(static=True, default=None)
    bounds: Any = eqx.field(static=True, default=None)  # (num_linear, has_h, specular indices, bound_tol)
    active: Any = None  # the used parameters (a family's program, `fitting._model.Tied`), for the bound rule
    verbose: Callable | None = eqx.field(static=True, default=None)
    damping: float = 1e-4  # mu's start: about the Gauss-Newton step (the default start is close; far starts raise it)
    norm: Callable = eqx.field(static=True, default=optx.max_norm)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        # No evaluation here: the first step evaluates at y itself (a zero step from an infinite
        # loss, always accepted), so the compiled loop holds one copy of `normal`, not two.
        k = y.shape[0]
        r, _, _, aux = jax.eval_shape(self.normal, y, args)
        zeros = lambda tree: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), tree)  # noqa: E731
        return _State(residual=zeros(r), gram=jnp.eye(k, dtype=y.dtype), grad=jnp.zeros(k, y.dtype), aux=zeros(aux),
                      loss=jnp.asarray(jnp.inf, y.dtype), damping=jnp.asarray(self.damping, y.dtype),
                      growth=jnp.asarray(2.0, y.dtype),
                      steps=jnp.array(0), terminate=jnp.array(False), result=optx.RESULTS.successful)

    def _scaled(self, value):
        return self.atol + self.rtol * jnp.abs(value)

    def step(self, fn, y, args, options, state: _State, tags):
        first = state.steps == 0
        d = jnp.diagonal(state.gram)
        floor = jnp.maximum(jnp.max(d), jnp.finfo(y.dtype).tiny) * jnp.finfo(y.dtype).eps
        # The damped step and the undamped (Gauss-Newton) one, in one batched solve.
        systems = jnp.stack([state.gram + state.damping * jnp.diag(jnp.maximum(d, floor)), state.gram + jnp.diag(jnp.finfo(y.dtype).eps * d + jnp.finfo(y.dtype).tiny)])
        delta, newton = spd_solve(systems, jnp.stack([-state.grad, -state.grad]))
        delta = jnp.where(first, 0, _at_most_a_tenth(y, delta))
        finite = jnp.all(jnp.isfinite(delta))
        y_trial = y + jnp.where(finite, delta, 0)
        # Stationary: the undamped step from y is within the tolerance (also where the loss is at its
        # rounding floor and no step can lower it).
        # Or the most the undamped step could gain is below the loss's own rounding: a gradient at
        # its rounding floor (sums over many noisy residuals) keeps that step above the tolerance.
        gain = -0.5 * (state.grad @ newton)
        flat = gain <= 16 * jnp.finfo(y.dtype).eps * state.loss
        stationary = ~first & ((self.norm(jnp.abs(newton) / self._scaled(y)) < 1) | flat)
        # A stationary y is the answer: no trial is evaluated (its pass over the pixels is skipped:
        # the trial is y itself, rejected) and the loop stops.
        r, gram, grad, aux = jax.lax.cond(stationary, lambda: (state.residual, state.gram, state.grad, state.aux),
                                          lambda: self.normal(y_trial, args))
        loss = _loss(r)
        predicted = -(state.grad @ delta + 0.5 * delta @ state.gram @ delta)
        ratio = (state.loss - loss) / jnp.where(predicted > 0, predicted, jnp.inf)
        accept = first | (~stationary & finite & jnp.isfinite(loss) & (loss < state.loss) & (ratio > 1e-4))
        y_small = self.norm(jnp.abs(y_trial - y) / self._scaled(y)) < 1
        f_small = self.norm(jax.tree.map(lambda a, b: jnp.abs(a - b) / self._scaled(b), r, state.residual)) < 1
        # The optimistix rule, for steps not shrunk by heavy damping (that makes any step small).
        terminate = (~first & accept & y_small & f_small & (state.damping <= 1)) | stationary
        if self.physical is not None:
            num_linear, has_h, specular, bound_tol = self.bounds
            stop = settled_at_bounds(self.physical(y), self.physical(y_trial), num_linear, has_h, specular, bound_tol,
                                     self.rtol, self.atol, self.active)
            terminate = terminate | (~first & accept & stop)
        factor = jnp.maximum(1 / 3, 1 - (2 * ratio - 1) ** 3)
        damping = jnp.where(first, state.damping, jnp.where(accept, state.damping * factor, state.damping * state.growth))
        growth = jnp.where(accept, 2.0, 2 * state.growth).astype(y.dtype)
        # Damped past use (a step 1e-16 of the Gauss-Newton one still raises the loss): no step
        # lowers the loss beyond rounding here, so stop; `diagnose` checks it is a minimum (KKT).
        stuck = damping > 1e16
        if self.verbose is not None:
            self.verbose(state.steps, y, state.loss)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(accept, a, b), new, old)  # noqa: E731
        new_state = _State(
            residual=keep(r, state.residual), gram=keep(gram, state.gram), grad=keep(grad, state.grad),
            aux=keep(aux, state.aux), loss=keep(loss, state.loss), damping=damping, growth=growth,
            steps=state.steps + 1, terminate=terminate | stuck,
            result=optx.RESULTS.successful,
        )
        return keep(y_trial, y), new_state, None

    def terminate(self, fn, y, args, options, state: _State, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def _at_most_a_tenth(y, delta):
    """`delta` with each falling coordinate clipped so that no parameter `softplus(y)` drops below a
    tenth of its value in one step.

    The softplus is flat far below 0: a Gauss-Newton step that sends a parameter there (h from
    1000 straight to its bound when the highlight is misplaced) leaves it without a gradient
    to come back. Each coordinate is clipped alone (scaling the whole step would stall the
    others while one coefficient falls to its bound); a clipped component keeps its sign, so a
    damped step stays a descent direction, and the trial is judged on the step taken.
    """
    return jnp.maximum(delta, softplus_inverse(softplus(y) / 10) - y)


def _loss(r) -> jax.Array:
    return 0.5 * sum(jnp.sum(x * x) for x in jax.tree.leaves(r))


def normal_in_y(model: Model, robust: Callable | None = None):
    """`normal(y, args)` for `ClosedFormLM` in the softplus coordinates of `fitting._model`.

    `args = (terms, target, sqrt_w, scale)` (`sqrt_w=None`: unit weights, as `evaluate`);
    `robust(r, scale)` maps the weighted residuals element-wise (`None`: least squares). Its
    `aux` is `(J^T J, J^T r, peak S)` in the physical parameters (what the fit reports; the
    solver's own are in `y`), with the largest `S(h)` of a counted value (0 without h).
    """

    def normal(y, args):
        terms, target, sqrt_w, scale = args
        theta = softplus(y)
        theta = theta.at[-1].add(1.0) if model.has_h else theta
        rho = None if robust is None else (lambda r: robust(r, scale))
        r, gram, grad, _, peak = evaluate(model, terms, target, sqrt_w, theta, rho, image=False)
        slope = jax.nn.sigmoid(y)  # d theta / d y
        gram_y, grad_y = gram * jnp.outer(slope, slope), grad * slope
        if isinstance(model, Tied):  # an unused slot: a diagonal row and no gradient, so it never moves
            used = model.active
            # The diagonal at the largest used one's, so that LM's damping floor (eps of the largest) is the model's own.
            unit = jnp.maximum(jnp.max(jnp.where(used, jnp.diagonal(gram_y), 0)), jnp.finfo(gram_y.dtype).tiny)
            gram_y = jnp.where(used[:, None] & used[None, :], gram_y, unit * jnp.eye(len(used), dtype=gram_y.dtype))
            grad_y = jnp.where(used, grad_y, 0)
        return r, gram_y, grad_y, (gram, grad, peak)

    return normal
