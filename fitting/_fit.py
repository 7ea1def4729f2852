"""`fit`: recover a Phong material from target images with an optimistix least-squares solve."""

import contextvars
import time
from dataclasses import dataclass, replace
from functools import partial
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
from diffphong import compiler_options, exported, jit, program_dir

from . import _batch
from ._linear import channel_blocks, grid_start, nnls, normal_equations, solve_linear, spd_solve
from ._model import MODELS, Model, Tied, family, family_slots, family_tie, from_physical, get_model, predict, to_physical
from ._problem import _LRU, FitError, Problem, build_problem, one_call
from ._result import FitResult, diagnose
from ._verdict import DEFAULT_TOLERANCE
from ._terms import log_base

SOLVERS = ("lm", "optimistix-lm", "dogleg", "gauss-newton", "bfgs", "varpro")
LOSSES = ("l2", "huber", "cauchy")
H_GRID = np.geomspace(1.0, 1000.0, 25)


@dataclass(frozen=True)
class _Config:
    model: str
    solver: Any  # a name from SOLVERS, or an optimistix solver (a hashable eqx.Module) used as given
    loss: str
    rtol: float
    max_steps: int
    verbose: bool
    unit_weight: bool = False  # `Problem.unit_weight`: the closed-form passes apply no weights
    tied: bool = False  # `model` is a family's carrier and the solve takes the fitted model's ties as data (`_plan`)


def _robust(r, loss: str, scale):
    """Residuals whose sum of squares is `2 sum rho(r)`: `sign(r) sqrt(2 rho(r))`, smooth at 0."""
    if loss == "l2":
        return r
    a = jnp.abs(r)
    safe = jnp.where(a > 0, a, 1)
    if loss == "huber":
        factor = jnp.where(a <= scale, 1, jnp.sqrt(scale * jnp.maximum(2 * a - scale, 0)) / safe)
    else:
        factor = jnp.where(a > 0, scale * jnp.sqrt(jnp.log1p((r / scale) ** 2)) / safe, 1)
    return r * factor


class Solved(eqx.Module):
    """What the compiled solve returns (physical parameters, in the units of the solve: target / scale).

    **Attributes:** `theta` `(k,)`; `result` (int: the index in `RESULT_NAMES` of optimistix's
    `RESULTS` item, -1 for one not named there); `steps` (int);
    `jtj` `(k, k)` and `grad` `(k,)` (`J^T J`, `J^T r` of the weighted residuals at `theta`);
    `rss`, `loss` (`0.5 sum rho(r)`); `peak` (peak specular / peak diffuse term, 0 without h);
    `fitted` `(P, 3)`; `loss_normal`: with a robust loss, `(J^T J, J^T r)` of its residuals
    `sign(r) sqrt(2 rho(r))` (`_robust`), whose gradient the minimum zeroes (`diagnose` tests
    that); `None` for least squares, where they are `jtj`, `grad`.
    """

    theta: jax.Array
    result: jax.Array
    steps: jax.Array
    jtj: jax.Array
    grad: jax.Array
    rss: jax.Array
    loss: jax.Array
    peak: jax.Array
    fitted: jax.Array
    loss_normal: tuple | None = None


# optimistix's RESULTS items by name. The solve returns the index of its item here, so that a
# process running a stored solve (the command line) reads the outcome without importing
# optimistix (half a second); its message is looked up only for a failure (`_message`).
RESULT_NAMES = ("successful", "max_steps_reached", "singular", "breakdown", "stagnation", "conlim", "nonfinite_input",
                "nonlinear_max_steps_reached", "nonlinear_divergence", "nonfinite")


def _result_code(result) -> jax.Array:
    """The index in `RESULT_NAMES` of an optimistix RESULTS item (traced), -1 if it is none of them."""
    import optimistix as optx

    # A chain of scalar selects, which XLA fuses into one kernel (a stack of the ten
    # comparisons compiled as ten: ~15 ms of compile each on the CPU).
    code = jnp.asarray(-1, jnp.int32)
    for i, name in reversed(list(enumerate(RESULT_NAMES))):
        code = jnp.where(result == getattr(optx.RESULTS, name), jnp.int32(i), code)
    return code


def converged(out: Solved) -> bool:
    """Whether optimistix reported success."""
    return int(out.result) == 0


def solver_name(solver) -> str:
    return solver if isinstance(solver, str) else type(solver).__name__


def _check_solver(solver):
    """A name from SOLVERS, or an optimistix least-squares solver or minimiser instance."""
    if isinstance(solver, str):
        return dp.check_option("solver", solver, SOLVERS)
    import optimistix as optx

    if not isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        raise dp.OptionError(f"unknown solver {solver!r}; valid: {', '.join(map(repr, SOLVERS))},"
                             " or an optimistix least-squares solver or minimiser (e.g. optx.LevenbergMarquardt(...))")
    try:
        hash(solver)  # it keys the compile cache
    except TypeError:
        raise dp.OptionError(f"solver {type(solver).__name__}: its fields must be Python numbers, not arrays"
                             " (the solver is part of the compiled program's key)") from None
    return solver


def _solver(cfg: _Config, atol, verbose):
    import lineax as lx
    import optimistix as optx

    if not isinstance(cfg.solver, str):
        return cfg.solver
    kw = dict(rtol=cfg.rtol, atol=atol, verbose=verbose)
    # Steps solve with the normal equations: J^T J is k x k (k <= 10) and costs one pass over
    # the m residuals, where a QR or SVD of the m x k Jacobian costs 15-30 times more. SVD of
    # the small matrix keeps rank-deficient steps (h has no effect when rs = 0) finite.
    if cfg.solver in ("optimistix-lm", "varpro"):  # "lm" is fitting._closed_form.ClosedFormLM (_solve)
        return optx.LevenbergMarquardt(**kw, linear_solver=lx.Normal(lx.Cholesky()))
    if cfg.solver == "dogleg":
        return optx.Dogleg(**kw, linear_solver=lx.Normal(lx.SVD()))
    if cfg.solver == "gauss-newton":
        return optx.GaussNewton(**kw, linear_solver=lx.Normal(lx.SVD()))
    return optx.BFGS(**kw)


def _print_step(step, loss, theta, names):
    values = ", ".join(f"{n}={v:.6g}" for n, v in zip(names, np.asarray(theta)))
    print(f"step {int(step):4d}  loss {float(loss):.6e}  {values}", flush=True)


def _solve(terms, target, weight, theta0, consts, tie=None, *, cfg: _Config) -> Solved:
    """One jit-compiled solve from the physical start `theta0`; `consts = (loss scale, atol)`.

    `tie` (`cfg.tied`): the fitted model's ties in the slots of its family's carrier
    (`fitting._model.family_tie`): `theta0` and the answer are then in the carrier's slots."""
    import optimistix as optx

    from ._bounds import StopAtBounds
    from ._closed_form import ClosedFormLM, normal_in_y

    model = get_model(cfg.model) if tie is None else Tied(jnp.asarray(tie), get_model(cfg.model))
    scale, atol = consts[0], consts[1]
    sqrt_w = jnp.sqrt(weight)
    varpro = cfg.solver == "varpro"
    y0 = _solver_start(model, theta0)
    if varpro:
        y0 = y0[-1:] if model.has_h else jnp.zeros((1,), y0.dtype)

    def theta_of(y):
        if not varpro:
            return to_physical(model, y)
        h = 1 + jax.nn.softplus(y[0])
        x, _ = solve_linear(model, terms, target, weight, h)
        # y holds h only; a diffuse model has no h to append (its y is a dummy that never moves)
        return jnp.concatenate([x, h[None]]) if model.has_h else x

    residual_at = _residual_of(model, cfg, terms, target, weight, scale)

    def residual(y, args):
        return residual_at(theta_of(y))

    def verbose(**kw):
        step = kw.get("num_steps", ("", 0))[1]
        loss = kw.get("loss_this_step", kw.get("loss", ("", jnp.nan)))[1]
        y = kw.get("y", ("", y0))[1]
        jax.debug.callback(partial(_print_step, names=model.names), step, loss, theta_of(y))

    bound_tol = _bound_tol(target.dtype)
    spec_idx = tuple(i for i, name in enumerate(model.names) if name.startswith("rs"))
    if cfg.solver == "lm":
        # LM on the normal equations in closed form, one pass over the pixels a step.
        robust = None if cfg.loss == "l2" else (lambda r, s: _robust(r, cfg.loss, s))
        solver = ClosedFormLM(rtol=cfg.rtol, atol=atol, normal=normal_in_y(model, robust),
                              physical=partial(to_physical, model), bounds=(model.num_linear, model.has_h, spec_idx, bound_tol),
                              active=model.active if isinstance(model, Tied) else None,
                              verbose=_lm_verbose(model) if cfg.verbose else None)
    else:
        solver = _solver(cfg, atol, verbose if cfg.verbose else False)
    # Minimisers (BFGS) keep their own state; the bound rule reads Gauss-Newton's.
    if isinstance(solver, optx.AbstractGaussNewton):
        solver = StopAtBounds(solver, theta_of, model.num_linear, model.has_h, spec_idx, bound_tol, cfg.rtol, atol)
    options = {"jac": "fwd"} if isinstance(solver, optx.AbstractGaussNewton | StopAtBounds) else {}
    normal = None
    if varpro and not model.has_h:
        y, result, steps = y0, optx.RESULTS.successful, jnp.asarray(0)
    else:
        args = (terms, target, None if cfg.unit_weight else sqrt_w, scale)
        sol = optx.least_squares(lambda y, _: residual(y, None), solver, y0, args, options=options,
                                 max_steps=cfg.max_steps, throw=False)
        y, result, steps = sol.value, sol.result, sol.stats["num_steps"]
        if cfg.solver == "lm" and cfg.loss == "l2":
            # J^T J, J^T r, peak S and the residual at the answer: the solver's last accepted pass
            normal = (sol.state.aux, sol.state.residual)

    theta = theta_of(y)
    return _answer(model, cfg, terms, target, weight, scale, theta, _result_code(result), jnp.asarray(steps),
                   normal)


def _exact(terms, target, weight, consts, *, cfg: _Config) -> Solved:
    """A matte model's least-squares fit, solved exactly: with no h the image is linear in the
    coefficients, so the fit is one non-negative least-squares problem (`solve_linear`: one pass
    over the pixels for the normal equations, then the exact enumeration), and the answer is
    its solution, bounds included. No start, no iterations, no finish: one program, where an
    iterative solve took three (the start, which is this NNLS already, the solve and the finish).

    The NNLS solves the normal equations, whose rounding is cond(G) eps: in float32 2e-4 off on the
    default scene (rgb-diffuse, noise-free). Two Gauss-Newton steps on the free coefficients, from
    residuals computed directly (`_polish`, the bounds the NNLS put at 0 held), refine it as an
    iterative solve would: 1.0e-6 there (the LM solve: 5.1e-7). In float64 they change ~nothing.
    """
    model = get_model(cfg.model)
    x, _ = solve_linear(model, terms, target, weight, jnp.ones((), target.dtype))
    x = _polish(x, model, _loss_and_normal_of(model, terms, target, weight), steps=2)
    zero = jnp.zeros((), jnp.int32)
    return _answer(model, cfg, terms, target, weight, consts[0], x, zero, zero)


def _solver_start(model: Model, theta) -> jax.Array:
    """The solver coordinates of a start `theta`, moved off the bounds first: softplus is flat
    there (a coefficient at 0, h at 1), and a solver started on them barely moves."""
    n = model.num_linear
    floor = 1e-6 * jnp.maximum(jnp.max(theta[:n]), 1e-12)
    return from_physical(model, jnp.concatenate([jnp.maximum(theta[:n], floor), jnp.maximum(theta[n:], 1.05)]))


def _residual_of(model: Model, cfg: _Config, terms, target, weight, scale):
    """`theta -> ` the (robust) weighted residuals `(3 P,)`, from the model image (one pass over every row)."""
    return lambda theta: _residuals(model, cfg, terms, target, weight, scale, theta).reshape(-1)


def _residuals(model: Model, cfg: _Config, terms, target, weight, scale, theta):
    """The (robust) weighted residuals `(P, 3)` of `terms`' rows at `theta`."""
    return _robust(jnp.sqrt(weight) * (predict(model, terms, theta) - target), cfg.loss, scale)


def _loss_of(model: Model, cfg: _Config, terms, target, weight, scale):
    """`theta -> 0.5 sum rho(r)` of the weighted residuals (`_residual_of`'s), over the tiles that hold rows."""

    def loss(theta):
        def one(t, target, weight):
            r = _residuals(model, cfg, t, target, weight, scale, theta)
            return (), (0.5 * jnp.sum(r * r),), ()

        return terms.over_rows(one, target, weight)[1][0]

    return loss


def _loss_and_normal_of(model, terms, target, weight, robust=None):
    """`theta -> (0.5 |r|^2, J^T J, J^T r)` of the (robust: `robust` maps the weighted residuals)
    residuals, in one pass over the pixels (`_polish`'s `at`)."""
    from ._closed_form import evaluate

    def at(theta):
        r, gram, grad, _, _ = evaluate(model, terms, target, jnp.sqrt(weight), theta, robust, image=False)
        return 0.5 * jnp.sum(r * r), gram, grad

    return at


def _answer(model: Model, cfg: _Config, terms, target, weight, scale, theta, result, steps,
            normal=None) -> Solved:
    """The `Solved` at `theta`: everything the diagnostics read, from one closed-form pass there.

    `normal`: `((J^T J, J^T r, peak S), r)` of the least-squares residuals at `theta`, where
    the solve has them (its last accepted pass, `normal_in_y`): then no pass is made with unit
    weights (the image is `r + target`), and one for the image alone otherwise.
    """
    from ._closed_form import evaluate, model_image_of

    counted = weight.T > 0  # terms are channels-first, (3, P)
    if normal is None:
        r, jtj, grad, image, spec_peak = evaluate(model, terms, target, jnp.sqrt(weight), theta)
        r = terms.untile(r)
    else:
        (jtj, grad, spec_peak), r = normal
        r = terms.untile(r)
        image = r + target.T if cfg.unit_weight else model_image_of(model, terms, theta)
    loss = 0.5 * jnp.sum(_robust(r, cfg.loss, scale) ** 2)
    loss_normal = None
    if cfg.loss != "l2":  # the robust loss's own normal equations: one more pass
        loss_normal = evaluate(model, terms, target, jnp.sqrt(weight), theta, lambda x: _robust(x, cfg.loss, scale),
                               image=False)[1:3]
    if model.has_h:
        peak = spec_peak / jnp.maximum(jnp.max(jnp.where(counted, terms.diffuse, 0)), 1e-300)
    else:
        peak = jnp.zeros((), theta.dtype)
    return Solved(theta=theta, result=result, steps=steps, jtj=jtj, grad=grad, rss=jnp.sum(r * r), loss=loss, peak=peak,
                  fitted=image.T, loss_normal=loss_normal)


def _near_bound(theta, model: Model, bound_tol: float):
    """`(near_zero, near_one)`: whether a solve's answer has a coefficient within `bound_tol` (of
    the largest) of 0, and h within `bound_tol` of 1, so that `_finish_at_bounds` tries the bound
    there (host or traced `theta`; False for non-finite values). A fit runs `_finished` when either is."""
    xp = jnp if isinstance(theta, jax.Array) else np
    n = model.num_linear
    near_zero = xp.any(theta[:n] <= bound_tol * xp.max(theta[:n]))
    return near_zero, (theta[-1] - 1 <= bound_tol) if model.has_h else xp.zeros((), bool)


def _held(theta, model: Model):
    """Which parameters sit exactly on their bound (a coefficient at 0, h at 1), as `_finish_at_bounds`
    leaves them: `_polish` holds these (traced `theta`)."""
    n = model.num_linear
    return jnp.concatenate([theta[:n] == 0, theta[n:] == 1])


def _finished(terms, target, weight, consts, theta, result, steps, *, cfg: _Config) -> Solved:
    """The second program of a solve whose answer `theta` lies next to a bound (`_near_bound`):
    the exact NNLS answers there (`_finish_at_bounds`), `_polish` of the other parameters if
    one of those put a parameter on its bound, and the answer (`result`, `steps`: the solve's,
    passed through).

    A program of its own, compiled and run only when a fit needs it: most answers lie off
    their bounds, and the solve's program then holds no copy of it (its compile time: one
    NNLS with its pass over the pixels, the candidates' losses, a polish step and the answer).
    """
    model = get_model(cfg.model)
    scale = consts[0]
    logb = log_base(terms)
    loss_of = _loss_of(model, cfg, terms, target, weight, scale)
    h = theta[-1] if model.has_h else jnp.ones((), theta.dtype)
    tol = _bound_tol(target.dtype)
    profiled = model.has_h and cfg.loss == "l2"
    xs, profile = _exact_at_bounds(model, terms, logb, target, weight, h, _near_bound(theta, model, tol)[1], tol,
                                   profiled)
    theta = _finish_at_bounds(theta, model, xs, loss_of, tol, profile if profiled else None)
    robust = None if cfg.loss == "l2" else (lambda r: _robust(r, cfg.loss, scale))
    at = _loss_and_normal_of(model, terms, target, weight, robust)
    theta = jax.lax.cond(jnp.any(_held(theta, model)), lambda th: _polish(th, model, at), lambda th: th, theta)
    return _answer(model, cfg, terms, target, weight, scale, theta, result, steps)


def _lm_verbose(model: Model):
    def verbose(step, y, loss):
        jax.debug.callback(partial(_print_step, names=model.names), step, loss, to_physical(model, y))

    return verbose


def _bound_tol(dtype) -> float:
    """How close to a bound (relative to the largest coefficient, or h - 1) counts as on it."""
    # Loose on purpose: near a bound the softplus makes each step shrink the distance by only a
    # few per cent (h - 1 from 1e-3 to 1e-5 takes ~100 steps), and the finish is exact anyway.
    return 1e-3


def _polish(theta, model, at, steps: int = 3):
    """Gauss-Newton steps on the parameters off their bounds, those exactly on one held there.

    Run (by `_finished`) only where `_finish_at_bounds` put a parameter on its bound: the solve
    stopped while it crept there, so the others may still be a little off. A step
    is kept only if it stays feasible and lowers the loss. `at(theta)` gives the loss and the
    `(J^T J, J^T r)` of the (robust) residuals in one pass, so each step costs one pass: the
    loop's first turn evaluates `theta` itself (a zero step, always kept), and each later
    turn the step from the best point so far (one copy of the pass in the program).
    """
    n = model.num_linear
    held = _held(theta, model)
    inf = jnp.asarray(jnp.inf, theta.dtype)
    eye = jnp.eye(theta.shape[0], dtype=theta.dtype)

    def step(i, carry):
        best, best_loss, gram, grad = carry
        gram = jnp.where(held[:, None] | held[None, :], 0, gram)
        d = jnp.sqrt(jnp.diagonal(gram))
        safe = jnp.where(d > 0, d, 1)
        # Unit-normalised columns, and the held (or empty) ones as identity rows: a zero step there.
        g = gram / jnp.outer(safe, safe) + jnp.diag(jnp.where(d > 0, 0, 1).astype(theta.dtype))
        delta = spd_solve(g, jnp.where(held, 0, grad) / safe) / safe
        cand = best - jnp.where((i == 0) | held, 0, delta)
        cand_loss, cand_gram, cand_grad = at(cand)
        ok = (i == 0) | (jnp.all(jnp.isfinite(cand)) & jnp.all(cand[:n] >= 0) & jnp.all(cand[n:] >= 1)
                         & (cand_loss < best_loss))
        keep = lambda new, old: jnp.where(ok, new, old)  # noqa: E731
        return keep(cand, best), keep(cand_loss, best_loss), keep(cand_gram, gram), keep(cand_grad, grad)

    return jax.lax.fori_loop(0, steps + 1, step, (theta, inf, eye, jnp.zeros_like(theta)))[0]


GOLDEN = 40  # golden-section steps of the profile near h = 1: its bracket shrinks 0.618^40 ~ 4e-9 times
NEAR_ONE = 8.0  # its bracket: [1, 1 + NEAR_ONE max(h - 1, bound_tol)]


def _exact_at_bounds(model: Model, terms, logb, target, weight, h, near_one, bound_tol, profile: bool):
    """The exact NNLS answers `_finish_at_bounds` tries, all from one copy of the NNLS in the program.

    Always the NNLS solutions at the solve's `h` and at h = 1. With `profile` (least squares,
    a model with h) and where `near_one` (the solve's h is next to 1), also the exact minimum
    of the profile `RSS(h) = min_{x >= 0} |r(x, h)|^2` over `[1, 1 + NEAR_ONE max(h - 1, bound_tol)]`
    by golden section. Near h = 1 the softplus that keeps h >= 1 flattens the loss in the
    solver's coordinates (dh/dy -> 0), so a solve stalls there short of a minimum at h = 1.0001
    (7 of 100 fits at 40x40 with 1% noise, before the profile); in h itself the profile is
    smooth and, over so short a bracket, unimodal.

    One loop evaluates the NNLS at a schedule of h: the solve's h, 1, the bracket's two inner
    points, then one point per golden-section step (the point that step places). Each of
    those was a copy of its own (a pass over the pixels and the NNLS enumeration: six in
    all), which made this program the largest of a fit. **Returns:** `(xs (2, n), (x, h))`:
    the answers at the solve's h and at 1, and the profile's minimum (the answer at 1 where no
    profile was run).
    """
    blocks = channel_blocks(model)
    ratio = 0.5 * (np.sqrt(5.0) - 1.0)
    lo, hi = jnp.ones_like(h), 1 + NEAR_ONE * jnp.maximum(h - 1, bound_tol)
    a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    x0 = jnp.zeros((model.num_linear,), h.dtype)
    inf = jnp.asarray(jnp.inf, h.dtype)

    def body(i, carry):
        xs, lo, hi, a, b, fa, fb, xa, xb = carry
        # The golden-section step (for i >= 4): the minimum lies in [lo, b] where f(a) <= f(b).
        left = fa <= fb
        lo2, hi2 = jnp.where(left, lo, a), jnp.where(left, b, hi)
        a2, b2 = jnp.where(left, hi2 - ratio * (hi2 - lo2), b), jnp.where(left, a, lo2 + ratio * (hi2 - lo2))
        at = jnp.select([i == 0, i == 1, i == 2, i == 3], [h, jnp.ones_like(h), a, b], jnp.where(left, a2, b2))
        x, f = nnls(*normal_equations(model, terms, target, weight, at, logb), None, blocks)
        xs = jnp.where(i < 2, xs.at[jnp.minimum(i, 1)].set(x), xs)
        step = i >= 4
        lo, hi = jnp.where(step, lo2, lo), jnp.where(step, hi2, hi)
        a, b = jnp.where(step, a2, a), jnp.where(step, b2, b)
        # The new point becomes a (left) or b; the other keeps its old value, moved over.
        fa, xa, fb, xb = (jnp.where(i == 2, f, jnp.where(step, jnp.where(left, f, fb), fa)),
                          jnp.where(i == 2, x, jnp.where(step, jnp.where(left, x, xb), xa)),
                          jnp.where(i == 3, f, jnp.where(step, jnp.where(left, fa, f), fb)),
                          jnp.where(i == 3, x, jnp.where(step, jnp.where(left, xa, x), xb)))
        return xs, lo, hi, a, b, fa, fb, xa, xb

    count = jnp.where(near_one, 4 + GOLDEN, 2) if profile else 2
    xs, _, _, a, b, fa, fb, xa, xb = jax.lax.fori_loop(
        0, count, body, (jnp.zeros((2, model.num_linear), h.dtype), lo, hi, a, b, inf, inf, x0, x0))
    ran = count > 2
    x = jnp.where(ran, jnp.where(fa <= fb, xa, xb), xs[1])
    return xs, (x, jnp.where(ran, jnp.where(fa <= fb, a, b), jnp.ones_like(h)))


def _finish_at_bounds(theta, model, xs, loss_of, bound_tol, profile=None):
    """Put parameters the solve left next to a bound exactly on it, when that lowers the loss.

    The linear coefficients at a fixed h are an exact NNLS problem, so the candidates are
    the NNLS solution at the solve's h (any coefficient near 0) and at h = 1 (h near 1); the
    best of them and the solve's own answer is kept. `diagnose` then checks it is a minimum.
    `xs` `(2, n)`: those two (`_exact_at_bounds`); `profile` (least squares): its profile
    minimum `(x, h)`, a candidate too where h is near 1.
    """
    n = model.num_linear
    near_zero, near_one = _near_bound(theta, model, bound_tol)
    options = [(jnp.concatenate([xs[0], theta[n:]]), near_zero)]
    if model.has_h:
        one = jnp.ones((1,), theta.dtype)
        options.append((jnp.concatenate([xs[1], one]), near_one))
    if profile is not None:
        options.append((jnp.concatenate([profile[0], profile[1][None]]), near_one))
    # Every loss in one pass over the pixels (vmapped: one loop in the program, not one per candidate).
    losses = jax.vmap(loss_of)(jnp.stack([theta] + [cand for cand, _ in options]))
    best, best_loss = theta, losses[0]
    for (cand, eligible), cand_loss in zip(options, losses[1:]):
        take = eligible & jnp.all(jnp.isfinite(cand)) & (cand_loss < best_loss)
        best, best_loss = jnp.where(take, cand, best), jnp.where(take, cand_loss, best_loss)
    return best


# A compiled solve holds its executable (a few MB). The program budget (`diffphong.set_program_budget`)
# bounds what a long session keeps; this bound only backs it up, and is as large: a smaller one evicts
# solves of a study's working set, which then compile again (each counted against the budget).
_COMPILED = _LRU(dp.DEFAULT_PROGRAM_BUDGET)
dp.on_release(lambda: _COMPILED.clear())  # with JAX's caches, when the program budget is passed


_COMPILER: list = []  # the thread `_prefetch` compiles in, made on first use
_PENDING: dict = {}  # compile key -> the future of a solve `_prefetch` queued and the thread has not finished


def _prefetch(cfg: _Config, args, name: str = "solve"):
    """A future of `_compiled(cfg, args)` (the solve) and when it ended, compiled in a thread of its own, or `None`
    where it is compiled already (or is batched, or prints per step, and compiled as usual).

    A first fit of new shapes would otherwise trace and compile the start's program and then
    the solve's, one after the other. XLA compiles without holding the GIL, so one program's
    compilation overlaps the other's tracing or compilation: on 2 cores, a fresh command-line
    fit with an empty cache took 0.4-0.5 s less (medians of 10 alternating runs), and the two
    programs compiled side by side 1.16 s against 1.35 s one after the other.
    `args`: the solve's arguments, the start as a `jax.ShapeDtypeStruct`.
    """
    key = _compile_key(cfg, args, name)
    if _batch.active() or cfg.verbose or _COMPILED.lookup(key) is not None:
        return None
    if key in _PENDING:  # queued already (`prefetch_solves`): the same compile, not a second one
        return _PENDING[key]
    return _in_thread(key, lambda: _compiled(cfg, args, name))


def _in_thread(key, compile_fn):
    """Queue `compile_fn()` (`-> (program, seconds)`) in the compile thread under `key` (`_PENDING`):
    a future of `(program, seconds, when it ended)`."""
    if not _COMPILER:
        import concurrent.futures

        _COMPILER.append(concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="fitting-compile"))
    # The caller's context (the command line's program cache, x64 set by `jax.enable_x64`) goes with it.
    x64 = bool(jax.dtypes.canonicalize_dtype(np.float64) == np.float64)  # the effective mode, as `_batch`'s

    def compile_in_thread():
        with jax.enable_x64(x64):
            compiled, seconds = compile_fn()
        return compiled, seconds, time.perf_counter()  # and when it ended

    future = _COMPILER[0].submit(contextvars.copy_context().run, compile_in_thread)
    _PENDING[key] = future
    future.add_done_callback(lambda _: _PENDING.pop(key, None))
    return future


def prefetch_solves(problem: Problem, models, *, solver, loss, rtol, max_steps, verbose, **_) -> None:
    """Queue the solve programs of `models` on `problem` in `_prefetch`'s thread, in that order (model
    selection's ladder, which fits every rung: each rung's solve then compiles while the rungs before
    it start and run, instead of beside its own start only; rungs of one family share one). `fit_problem`
    waits for its own. The options are those model selection passes to `fit_problem` (the rest, `**_`,
    do not change the program)."""
    for name in models:
        plan = _plan(problem, get_model(name), solver, loss, rtol, max_steps, verbose)
        _prefetch(plan.cfg, plan.shapes(problem), plan.program)


@dataclass(frozen=True)
class _Plan:
    """How a model's solve runs on a problem: its program's static options (`cfg`) and, where the
    solve is its family's (`tie` not None), the model's ties and its parameters' slots there."""

    cfg: _Config
    tie: np.ndarray | None = None
    slots: np.ndarray | None = None
    program: str = "solve"  # or "exact" (`_exact`: a matte least-squares fit, no start)

    def shapes(self, problem: Problem) -> tuple:
        """The solve's arguments, the start and the ties as `jax.ShapeDtypeStruct`s (`_prefetch`'s)."""
        dtype = problem.target.dtype
        if self.program == "exact":
            return problem.terms, problem.target, problem.weight, jax.ShapeDtypeStruct((2,), dtype)
        k = get_model(self.cfg.model).num_params
        out = (problem.terms, problem.target, problem.weight, jax.ShapeDtypeStruct((k,), dtype),
               jax.ShapeDtypeStruct((2,), dtype))
        return out if self.tie is None else out + (jax.ShapeDtypeStruct(self.tie.shape, self.tie.dtype),)

    def args(self, problem: Problem, theta, consts) -> tuple:
        """The solve's arguments from a start `theta` in the model's own parameters."""
        base = (problem.terms, problem.target, problem.weight)
        if self.program == "exact":
            return base + (consts,)
        if self.tie is None:
            return base + (theta if isinstance(theta, jax.Array) else np.asarray(theta, problem.target.dtype), consts)
        full = np.zeros(get_model(self.cfg.model).num_params, problem.target.dtype)
        full[self.slots] = np.asarray(theta)  # unused slots: 0 (held there; no effect on the image)
        return base + (full, consts, self.tie)

    def own(self, out: Solved) -> Solved:
        """A family's answer (host arrays) in the model's own parameters."""
        if self.tie is None:
            return out
        s = self.slots
        ix = np.ix_(s, s)
        normal = None if out.loss_normal is None else (out.loss_normal[0][ix], out.loss_normal[1][s])
        return replace(out, theta=out.theta[s], jtj=out.jtj[ix], grad=out.grad[s], loss_normal=normal)


def _plan(problem: Problem, mdl: Model, solver, loss, rtol, max_steps, verbose) -> _Plan:
    """`mdl`'s solve on `problem`. With the default solver (`"lm"`, not verbose) it runs in its
    family's program (`fitting._model.family`: one for the models with h, one for the matte
    ones), its ties given as data, so that the models of a family compile one solve, not one
    each. A matte model's least-squares fit is solved exactly instead (`_exact`), in its own
    program, for `"lm"` and for `"varpro"` (whose projection of the linear part is that exact
    solve, and leaves nothing else without h). Other solvers compile per model."""
    rtol = float(solve_rtol(solver, rtol, problem.target.dtype))
    named = solver if isinstance(solver, str) and not verbose else None
    if named in ("lm", "varpro") and not mdl.has_h and loss == "l2":
        # One program whichever of the two asked for it (the solver is not in it).
        # Nor do the solver's tolerance and step limit: no iterations.
        return _Plan(_Config(mdl.name, "lm", loss, 0.0, 0, False, problem.unit_weight), program="exact")
    if named == "lm":
        carrier = family(mdl)
        cfg = _Config(carrier.name, solver, loss, rtol, max_steps, False, problem.unit_weight, tied=True)
        return _Plan(cfg, family_tie(mdl, problem.target.dtype), family_slots(mdl))
    return _Plan(_config(problem, mdl, solver, loss, rtol, max_steps, verbose))


def _config(problem: Problem, mdl: Model, solver, loss, rtol, max_steps, verbose) -> _Config:
    """The static options of `mdl`'s own (untied) programs on `problem` (their compiled programs' key with the shapes)."""
    return _Config(mdl.name, solver, loss, float(solve_rtol(solver, rtol, problem.target.dtype)), max_steps,
                   bool(verbose), problem.unit_weight)


def _compile_key(cfg: _Config, args, name: str) -> tuple:
    return (name, cfg, jax.tree.structure(args), tuple((x.shape, x.dtype) for x in jax.tree.leaves(args)))


def _compiled(cfg: _Config, args, name: str = "solve"):
    """The compiled program `name` (`"solve"`: `_solve`; `"finish"`: `_finished`; `"exact"`: `_exact`) for these static
    options and argument shapes, compiled on first use. **Returns:** `(program, compile seconds)`."""
    fun = partial({"solve": _solve, "finish": _finished, "exact": _exact}[name], cfg=cfg)
    if _batch.active() and not cfg.verbose:  # fit_many: run with the batch's other solves
        return (lambda *a: _batch.batched(name, cfg, fun, a)), 0.0
    key = _compile_key(cfg, args, name)
    compiled = _COMPILED.lookup(key)
    if compiled is not None:
        return compiled, 0.0
    start = time.perf_counter()
    single = all(x.dtype != jnp.float64 for x in jax.tree.leaves(args))
    # optimistix makes some internal constants (e.g. LM's step size) at the default float
    # width; under x64 a float32 problem would then mix widths, so trace it without x64.
    with jax.enable_x64(not single and jax.config.jax_enable_x64):
        # A stored program where the command line keeps them (diffphong._programs); verbose
        # prints from a host callback, which JAX cannot export.
        jitted = jax.jit(fun if cfg.verbose else exported(name, fun, args, static=cfg), compiler_options=compiler_options())
        compiled = jitted.lower(*args).compile()
    _COMPILED[key] = compiled
    return compiled, time.perf_counter() - start


def _check_init(init, model) -> np.ndarray:
    if isinstance(init, dict):
        init = dp.Material(**init)
    if not isinstance(init, dp.Material):
        raise FitError(f"init must be a diffphong.Material or a dict of ra, rd, rs, h; got {type(init).__name__}")
    return model.theta_from_material(init)


def fit(
    targets,
    scenes,
    options: dp.RenderOptions | None = None,
    *,
    shading: str | None = None,
    specular: str | None = None,
    interpolation: str | None = None,
    two_sided: bool | None = None,
    shadows: bool | None = None,
    model: str = "auto",
    solver="lm",
    init=None,
    mask=None,
    weights=None,
    loss: str = "l2",
    loss_scale: float | None = None,
    max_steps: int = 256,
    rtol: float | None = None,
    atol: float | None = None,
    verbose: bool = False,
    throw: bool = False,
    starts: int = 1,
    seed: int = 0,
    tolerance: float | None = None,
    edges: str = "auto",
    free=(),
    priors: dict | None = None,
    albedo=None,
) -> FitResult:
    """Recover the Phong material `(ra, rd, rs, h)` from target images of known scenes.

    Rasterisation and every material-independent term are computed once (and reused by the
    next fit of the same scene objects with the same options and counted pixels); the solve is
    one jit-compiled optimistix least-squares call on the residuals
    `sqrt(w) (I(theta) - target)` over covered, finite, unsaturated pixels, with
    forward-mode Jacobians and the constraints `ra, rd, rs >= 0`, `h >= 1` kept by a
    softplus reparametrisation (`fitting._model`). A second fit with inputs of the same
    shapes reuses the compilation.

    **Arguments:**

    - `targets`: one image or a list: `(H, W, 3)`/`(H, W)` linear float arrays, integer
      arrays of sRGB code values, or paths read with `diffphong.read_image_info` (LDR
      files are decoded to linear and their pixels at the top code value are masked).
    - `scenes`: one `diffphong.Scene`, or one per target (views/lightings fitted jointly).
    - `options`: a `diffphong.RenderOptions` (shading, specular, interpolation, two_sided, shadows),
      e.g. the one `diffphong.load_scene` returns; default `RenderOptions()`.
    - `shading`, `specular`, `interpolation`, `two_sided`, `shadows`: the same options as keywords
      (`shadows="auto"`: fitted without cast shadows, and again with them only where the first fit does
      not explain the target; the result's `options["shadows"]` says which it used and
      `options["shadows_selected"]` why),
      as `diffphong.shade`. Beside `options`, a keyword that disagrees with it raises
      `OptionError` naming it; `shading="auto"` and `specular="auto"` (choose by BIC, below)
      are the exception: they replace that one field of `options`.
    - `model`: `"auto"` (the default: the ladder below, chosen by BIC; at most about twice
      the cost of one `"rgb"` fit), `"gray"` (ra, rd, rs, h), `"rgb"` (RGB ra, rd, rs; h),
      `"diffuse"` (ra, rd), `"rgb-diffuse"` (RGB ra, rd: a matte coloured surface) or
      `"rgb-white-specular"` (RGB ra, rd; scalar rs, h).
    - `solver`: `"lm"` (`fitting._closed_form.ClosedFormLM`, an optimistix solver: a
      Levenberg-Marquardt on `J^T J`, `J^T r` in closed form, one pass over the pixels a
      step), `"optimistix-lm"` (`optimistix.LevenbergMarquardt`, forward-mode Jacobians),
      `"dogleg"`, `"gauss-newton"`, `"bfgs"` or `"varpro"` (variable
      projection: exact NNLS for the linear coefficients, LM on h alone); or an optimistix
      least-squares solver or minimiser instance (e.g.
      `optx.LevenbergMarquardt(rtol=1e-8, atol=1e-10)`), used as given: its own `rtol`,
      `atol` and `verbose` hold (so `rtol=`, `atol=`, `verbose=` raise `OptionError`
      beside it), with the fitter's stop-at-bounds rule added to Gauss-Newton-family
      solvers. The solve sees the target divided by a power of two near its peak, so
      `atol` is relative to a peak of about 1. Its fields must be Python numbers (it keys
      the compile cache).
    - `init`: a `diffphong.Material` (or dict) to start from; default: the NNLS solution
      at the best h of a log grid from 1 to 1000.
    - `mask`, `weights`: per pixel `(H, W)` or `(H, W, 3)` (one, or a list per target);
      background pixels never count.
    - `loss`: `"l2"`, `"huber"` or `"cauchy"`; `loss_scale` (the residual size where the
      robust loss turns from quadratic) defaults to 1% of the 99th percentile of the
      counted target values.
    - `max_steps`, `rtol`, `atol`: solver limits; `rtol` defaults to 1e-10 (float64) or 1e-6
      (float32), `atol` to 100 ulps of the largest weighted target value.
    - `verbose`: print one line per iteration. `throw`: raise `FitError` on failure.
    - `starts`: multi-start: the default (or given) start plus `starts - 1` random ones
      (seeded by `seed`); the best solution is kept and `starts_agreed` says how many of
      the starts reached it.
    - `edges`: `"exclude"` leaves out the covered pixels whose footprint may cross a silhouette
      or an occluding edge (`fitting._problem.partial_pixels`, from the rasterizer's depth), or a
      crease where the shading normal jumps (`fitting._problem.crease_pixels`: a cylinder's rim), a
      face that turns from a light its shading normal still faces, with smooth shading and no
      `shadows` (`fitting._problem.terminator_pixels`: a renderer with shadow rays darkens it), and
      with `shadows` and Phong shading a shadow's edge (`fitting._problem.shadow_edges`): an
      antialiased target (a photograph, most renderers) averages them over two surfaces, or light
      and shadow, which the point-sampled model cannot reproduce; `"keep"` fits them; `"auto"` (the default)
      excludes them where the target bleeds into the background next to its silhouette
      (`fitting._problem.bleeds`: antialiased, against the background noise's own correlation), and
      keeps them in a point-sampled target but for the covered rim pixels that hold exactly the
      value of a background of one value (another renderer's rasterization rule left them
      uncovered: `fitting._problem.rim_as_background`) and the ties, whose surface changes when the
      sample moves by 1/128 pixel (another rasterizer's rounding may give them the other surface:
      `fitting._problem.tie_pixels`).
    - `tolerance`: the systematic residual, relative to the target's peak, below which the
      verdict calls no misfit however significant (`fitting._verdict`); default 1e-3, above the
      ~1e-7 by which float32 renderers (ours, OpenGL's) differ from the float64 model and the
      2-4e-4 by which an antialiased image's area means differ from point samples on a small object.

    - `free`: scene parameters fitted with the material (`fitting._lights`): `"lights.position"`,
      `"lights.intensity"` (every light's), `"lights[i].position"`, `"lights[i].intensity"` (light
      i's; an intensity the scene gives white stays white, one number) and `"ambient"`; a list, or
      one comma-separated string. Default none: the scene's lights and ambient are known. Every
      view must share one lighting. With `model="auto"` they are freed only where the fit with the
      scene's lights does not explain the target (`options["free_selected"]` says which happened).
      The result's `params` and `stderr` then hold them too (`lights[0].position_x`, ...,
      `lights[1].intensity`, `ambient_r`, ...) and `scene` is the scene with the fitted values.
    - `priors`: `{name: sigma}` or `{name: (value, sigma)}` (names as `free`'s; numbers or arrays
      of the parameter's size; the value defaults to the scene's): a measurement `value +- sigma`
      of a free parameter, entered as residual rows. Where every light's intensity (or the
      ambient) is free with no prior, rd and rs (ra) share one undetermined scale with it: the fit
      holds one at its scene value, says so and does not succeed (`options["identified"]` names
      the products the images determine).
    - `albedo`: a `diffphong.Albedo` (parts, vertex colours or a texture) whose values are fitted with
      uniform ra, rs and h (`fitting._albedo`); its layout is the template, its mean colour the weak
      prior's centre. Needs a known `shading` and `specular` (and `shadows` True or False); the lights
      are known. The result's
      `albedo` is the fitted map (NaN where the data do not determine a value), `albedo_stderr` and
      `albedo_determined` its standard errors and mask, and `params` holds ra, rs and h. A list of
      templates, coarse to fine (e.g. `[parts, texture]`), is a ladder: one uniform material first
      (`model` as given), then each map, climbing only where the rung below does not explain the
      target; the first success is kept, and `candidates` and `options["albedo_path"]` say which rungs were fitted.

    `model="auto"` (and `shading="auto"`, `specular="auto"`) chooses by BIC among the
    candidates, see `fitting._select`. A fit whose residuals the model does not explain
    (spatially structured beyond the noise estimated from the target: `fitting._verdict`)
    returns `success=False`, `explained=False` and a message naming what to try.

    **Returns:** a `FitResult`; its `wall_seconds` is this call's, entry to return.
    """
    entry = time.perf_counter()
    if isinstance(albedo, (list, tuple)):  # the ladder: uniform, then each map in the order given
        return _albedo_ladder(entry, targets, scenes, options, **{
            k: v for k, v in locals().items() if k not in ("entry", "targets", "scenes", "options")})
    if albedo is not None:  # before shadows="auto": an albedo fit refuses "auto"
        return _albedo_fit(entry, targets, scenes, options, albedo=albedo, shading=shading, specular=specular,
                           interpolation=interpolation, two_sided=two_sided, shadows=shadows, mask=mask,
                           weights=weights, edges=edges, loss=loss, rtol=rtol, tolerance=tolerance, free=free,
                           priors=priors, model=model, throw=throw, init=init, starts=starts)
    if isinstance(init, dp.Material) and isinstance(init.rd, dp.Albedo):
        raise FitError("init's rd is an albedo map, but init takes a uniform material: an albedo map is fitted"
                       " with fit(albedo=the map)")
    if isinstance(shadows, str) and shadows == "auto":
        return _shadows_auto(entry, targets, scenes, options, **{
            k: v for k, v in locals().items() if k not in ("entry", "targets", "scenes", "options", "shadows")})
    if (free is not None and len(free)) or priors is not None:
        return _free_fit(entry, targets, scenes, options, **{
            k: v for k, v in locals().items() if k not in ("entry", "targets", "scenes", "options")})
    shading, specular, interpolation, two_sided, shadows = _render_options(
        options, shading=shading, specular=specular, interpolation=interpolation, two_sided=two_sided, shadows=shadows)
    dp.check_option("model", model, MODELS + ("auto",))
    solver = _check_solver(solver)
    dp.check_option("loss", loss, LOSSES)
    if not isinstance(solver, str):
        for name, value in (("rtol", rtol), ("atol", atol), ("verbose", verbose or None)):
            if value is not None:
                raise dp.OptionError(f"{name}={value!r} beside a solver instance: set it on the solver"
                                     f" ({type(solver).__name__}), which is used as given")
    if solver == "varpro" and loss != "l2":
        raise FitError("solver 'varpro' solves the linear part in the least-squares sense: use loss='l2'")
    if not (isinstance(max_steps, int) and max_steps > 0):
        raise FitError(f"max_steps must be a positive integer, got {max_steps!r}")
    if not (isinstance(starts, int) and starts >= 1):
        raise FitError(f"starts must be a positive integer, got {starts!r}")
    tolerance = DEFAULT_TOLERANCE if tolerance is None else tolerance
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not 0 <= tolerance < 1:
        raise FitError(f"tolerance must be a number in [0, 1) (a fraction of the target's peak), got {tolerance!r}")
    fit_options = dict(solver=solver, init=init, loss=loss, loss_scale=loss_scale, max_steps=max_steps, rtol=rtol,
                       atol=atol, verbose=verbose, throw=throw, starts=starts, seed=seed, tolerance=float(tolerance))
    dp.check_option("edges", edges, ("auto", "exclude", "keep"))
    geometry = dict(interpolation=interpolation, two_sided=two_sided, mask=mask, weights=weights, edges=edges,
                    shadows=shadows)
    if "auto" in (model, shading, specular):
        from ._select import select

        result = select(targets, scenes, model=model, shading=shading, specular=specular, geometry=geometry,
                        options=fit_options)
    else:
        t0 = time.perf_counter()
        problem = build_problem(targets, scenes, shading=shading, specular=specular, **geometry)
        result = fit_problem(problem, model, setup_seconds=time.perf_counter() - t0,
                             labels=dict(shading=shading, specular=specular, interpolation=interpolation,
                                         two_sided=two_sided, shadows=shadows), **fit_options)
    end = time.perf_counter()
    return replace(result, wall_seconds=end - entry, compile_wall_seconds=dp.compile_wall_seconds(entry, end))


def _check_albedo_fit(albedos, options, *, shading, specular, interpolation, two_sided, shadows, loss, init, starts,
                      free, priors, model=None) -> tuple:
    """Refuses what a fit of albedo maps does not take, one condition and message each: for `fit(albedo=map)`,
    and for a ladder before its uniform rung runs (`model=None`: the ladder passes `model` to that rung).
    Returns the render options resolved against `options` (`_render_options`)."""
    for a in albedos:
        if not isinstance(a, dp.Albedo):
            raise FitError(f"albedo must be a diffphong.Albedo (its layout: parts, vertices or texture), got {type(a).__name__}")
    auto = isinstance(shadows, str)  # "auto", before options resolve (they refuse it)
    resolved = _render_options(options, shading=shading, specular=specular, interpolation=interpolation,
                               two_sided=two_sided, shadows=None if auto else shadows)
    refused = (
        ("auto" in resolved[:2], "fitting an albedo map takes a known shading and specular (not 'auto')"),
        (loss != "l2", f"fitting an albedo map is a least-squares fit: loss='l2', not loss={loss!r}"),
        (init is not None or starts != 1, "init and starts are not taken with albedo: the solve is exact for each h"
         " and searches every h; the template's mean colour is the prior's centre"),
        (auto, "fitting an albedo map takes known shadows: shadows=True or False, not 'auto'"),
        ((free is not None and len(free)) or priors is not None,
         "an albedo map is fitted with known lights: free and priors are not taken with albedo"),
        (any(a.ambient for a in albedos), "fitting an albedo map with the ambient tied to it (ambient=True) is not"
         " built yet; fit with ambient=False (a uniform ra)"),
        (model not in (None, "auto", "albedo"), f"an albedo map's fit has its own model (RGB ra and rs, h, the map):"
         f" model={model!r} is not taken with albedo"))
    for bad, message in refused:
        if bad:
            raise FitError(message)
    return resolved


def _albedo_fit(entry, targets, scenes, options, *, albedo, shading, specular, interpolation, two_sided, shadows,
                mask, weights, edges, loss, rtol, tolerance, free, priors, model, throw, init, starts) -> FitResult:
    """`fit` of an albedo map (`fitting._albedo`)."""
    from ._albedo import fit_albedo

    shading, specular, interpolation, two_sided, shadows = _check_albedo_fit(
        [albedo], options, shading=shading, specular=specular, interpolation=interpolation, two_sided=two_sided,
        shadows=shadows, loss=loss, init=init, starts=starts, free=free, priors=priors, model=model)
    dp.check_option("edges", edges, ("auto", "exclude", "keep"))
    geometry = dict(interpolation=interpolation, two_sided=two_sided, mask=mask, weights=weights, edges=edges,
                    shadows=shadows)
    tolerance = DEFAULT_TOLERANCE if tolerance is None else tolerance
    result = fit_albedo(targets, scenes, albedo, shading=shading, specular=specular, geometry=geometry,
                        options=dict(loss=loss, rtol=rtol, tolerance=float(tolerance)))
    end = time.perf_counter()
    result = replace(result, wall_seconds=end - entry, compile_wall_seconds=dp.compile_wall_seconds(entry, end))
    if throw and not result.success:
        raise FitError(f"fit failed: {result.message}")
    return result


def _albedo_ladder(entry, targets, scenes, options, *, albedo, throw, **keywords) -> FitResult:
    """`fit(albedo=[map, ...])`: one uniform material first (`model` as given, default its own ladder), then
    each map in the order given, a rung climbed only where the one below does not explain the target
    (DESIGN.md's sequential rule); the first success is kept. Where none succeeds, the fitted rung with the
    least BIC is returned, not a success. `candidates` lists every rung fitted, with its parameter count
    (a map's: 3 per determined value, with ra, rs and h), RSS and BIC."""
    from ._select import _bic_of, _why_not

    if not albedo or not all(isinstance(a, dp.Albedo) for a in albedo):
        raise FitError("albedo as a ladder is a list of diffphong.Albedo templates, coarse to fine (e.g. [parts,"
                       f" texture]); got {[type(a).__name__ for a in albedo] or 'an empty list'}")
    _check_albedo_fit(albedo, options, **{name: keywords[name] for name in (  # before the uniform rung runs
        "shading", "specular", "interpolation", "two_sided", "shadows", "loss", "init", "starts", "free", "priors")})
    fits, rows = [], []
    for rung in (None, *albedo):
        if fits and fits[-1].explained is not False:
            break  # the rung below explains the target (or failed for another reason): no higher rung pays
        if rung is None:
            r = fit(targets, scenes, options, throw=False, **keywords)
            label, k = f"uniform: {r.model}", len(r.params)
        else:
            r = fit(targets, scenes, options, albedo=rung, throw=False,
                    **{n: v for n, v in keywords.items() if n not in ("model",)})
            determined = int(np.sum(r.albedo_determined)) if r.albedo_determined is not None else 0
            label, k = f"albedo {rung.kind} ({rung.size} values)", len(r.params) + 3 * determined
        fits.append(r)
        rows.append(dict(label=label, model=r.model, k=k, rss=r.rmse**2 * r.num_residuals,
                         bic=_bic_of(r.rmse, r.num_residuals, k), success=r.success, chosen=False, why=_why_not(r)))
        if r.success:
            break
    chosen = next((i for i, r in enumerate(fits) if r.success), min(range(len(rows)), key=lambda i: rows[i]["bic"]))
    rows[chosen]["chosen"] = True
    result = fits[chosen]
    if throw and not result.success:
        raise FitError(f"fit failed: {result.message}")
    end = time.perf_counter()
    path = " -> ".join(row["label"] for row in rows)
    return replace(result, candidates=tuple(rows), options={**result.options, "albedo_path": path},
                   wall_seconds=end - entry, compile_wall_seconds=dp.compile_wall_seconds(entry, end))


def _free_fit(entry, targets, scenes, options, *, free, priors, model, throw, **keywords) -> FitResult:
    """`fit` with `free` scene parameters: the fit with the scene's lights first (the start, and with
    `model="auto"` the answer where it explains the target), then the joint fit (`fitting._lights`)."""
    from ._lights import blocks_of, fit_free, priors_of

    first = scenes[0] if isinstance(scenes, (list, tuple)) and scenes else scenes
    if not isinstance(first, dp.Scene):
        raise FitError(f"scene 0 must be a diffphong.Scene, got {type(first).__name__}")
    blocks = blocks_of(free or (), first)
    if not blocks:
        raise FitError("priors were given but free names no parameter: name the parameters to fit in free")
    priors_of(priors, blocks, first)  # a bad name or sigma fails here, before any fit
    with one_call():  # the joint fit's problem is the start's
        start = fit(targets, scenes, options, model=model, throw=False, **keywords)
        names = tuple(b.name for b in blocks)
        if model == "auto" and start.success:
            why = "the scene's lights explain the target: none of " + ", ".join(names) + " freed"
            return replace(start, options={**start.options, "free": (), "free_selected": why})
        if start.material is None:
            return start
        o = start.options
        geometry = dict(interpolation=o["interpolation"], two_sided=o["two_sided"], mask=keywords["mask"],
                        weights=keywords["weights"], edges=keywords["edges"], shadows=o["shadows"])
        limits = dict(rtol=keywords["rtol"], atol=keywords["atol"], max_steps=keywords["max_steps"],
                      tolerance=start.tolerance)
        result = fit_free(targets, scenes, free=free, priors=priors, model=start.model, shading=o["shading"],
                          specular=o["specular"], geometry=geometry, options=limits, start=start)
    if model == "auto":
        why = f"the scene's lights do not explain the target ({start.message}): freed " + ", ".join(names)
        result = replace(result, options={**result.options, "free_selected": why}, candidates=start.candidates)
    if throw and not result.success:
        raise FitError(f"fit failed: {result.message}")
    end = time.perf_counter()
    return replace(result, wall_seconds=end - entry, compile_wall_seconds=dp.compile_wall_seconds(entry, end))


def _shadows_auto(entry, targets, scenes, options, **keywords) -> FitResult:
    """`fit(..., shadows="auto")`: the seed's model first; cast shadows only where it does not explain the
    target (DESIGN.md's sequential rule), kept where that fit is a success. A scene whose shadows change
    no counted pixel (a convex mesh) is explained, or not, alike either way: it is never fitted twice."""
    throw = keywords.pop("throw")

    def with_shadows(value: bool):  # "auto" replaces options.shadows, as shading="auto" replaces its field
        return None if options is None else dp.RenderOptions.replace(options, shadows=value)

    first = fit(targets, scenes, with_shadows(False), shadows=False, throw=False, **keywords)
    chosen, why = first, "without: the model without them explains the target"
    if not first.success and first.explained is False:
        second = fit(targets, scenes, with_shadows(True), shadows=True, throw=False, **keywords)
        if second.success:
            chosen, why = second, "with: the model without them does not explain the target, with them it does"
        else:
            why = "without: the model does not explain the target with them either"
    if throw and not chosen.success:
        raise FitError(f"fit failed: {chosen.message}")
    end = time.perf_counter()
    return replace(chosen, options={**chosen.options, "shadows_selected": f"auto, {why}"}, wall_seconds=end - entry,
                   compile_wall_seconds=dp.compile_wall_seconds(entry, end))


_NO_OPTIONS = dp.RenderOptions()  # `options=None`: the defaults


def _render_options(options, **keywords) -> tuple:
    """`(shading, specular, interpolation, two_sided, shadows)` from `options` and the keywords (`None`: not given).

    As `diffphong`'s rule for `render`: a keyword that disagrees with `options` raises
    `OptionError` naming it. `"auto"` (shading, specular) is the fitter's own value, which a
    `RenderOptions` cannot hold: it replaces that field.
    """
    for name, valid in (("shading", dp.SHADINGS + ("auto",)), ("specular", dp.SPECULARS + ("auto",)),
                        ("interpolation", dp.INTERPOLATIONS)):
        if keywords[name] is not None:
            dp.check_option(name, keywords[name], valid)
    auto = {k: v for k, v in keywords.items() if k in ("shading", "specular") and v == "auto"}
    given = {k: v for k, v in keywords.items() if v is not None and k not in auto}
    if options is None:
        options = _NO_OPTIONS
    elif not isinstance(options, dp.RenderOptions):
        raise dp.OptionError(f"options must be a diffphong.RenderOptions, got {type(options).__name__}")
    else:
        for name, value in given.items():
            if getattr(options, name) != value:
                raise dp.OptionError(f"{name}={value!r} conflicts with options.{name}={getattr(options, name)!r};"
                                     " give one or the other")
    # The methods called through the class: equinox binds a Module's method anew on every access
    # from an instance (~0.05 ms each here, which every fit would pay). replace() validates
    # two_sided too, and returns one shared instance per distinct value.
    resolved = {**dp.RenderOptions.as_dict(dp.RenderOptions.replace(options, **given)), **auto}
    return tuple(resolved[name] for name in ("shading", "specular", "interpolation", "two_sided", "shadows"))


def _message(out: Solved) -> str:
    """optimistix's result in words (`optx.RESULTS[item]`, public): its first sentence (lineax's advice that follows is for solver authors)."""
    code = int(out.result)
    if code == 0:
        return ""
    if code < 0:
        return "The solve failed with an optimistix result this version does not name."
    import optimistix as optx

    text = " ".join(optx.RESULTS[getattr(optx.RESULTS, RESULT_NAMES[code])].split())
    return text.split(". ")[0].rstrip(".") + "." if text else ""


def _random_start(mdl, theta0: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A perturbed start for multi-start: coefficients scaled by up to 4x, h log-uniform in [1, 1000]."""
    theta = np.array(theta0, np.float64)
    n = mdl.num_linear
    theta[:n] = np.maximum(theta[:n], 1e-3 * max(theta[:n].max(), 1e-9)) * np.exp(rng.uniform(-1.4, 1.4, n))
    if mdl.has_h:
        theta[-1] = float(np.exp(rng.uniform(0.0, np.log(1000.0))))
    return theta


def _agree(a: np.ndarray, b: np.ndarray, tol: float = 1e-4) -> bool:
    return bool(np.all(np.abs(a - b) <= tol * np.maximum(np.abs(b), 1e-3 * np.max(np.abs(b)))))


def fit_problem(
    problem: Problem, model: str, *, solver="lm", init=None, loss="l2", loss_scale=None, max_steps=256,
    rtol=None, atol=None, verbose=False, throw=False, starts=1, seed=0, setup_seconds=0.0, labels=None,
    start_h=None, tolerance=DEFAULT_TOLERANCE,
) -> FitResult:
    """Fit one material model to an already built `Problem` (what `fit` and model selection share).

    `start_h` (model selection's ladder): without `init`, start from the exact NNLS solution
    at this h instead of the start grid (e.g. the h of the rung below).
    """
    entered = time.perf_counter()
    mdl = get_model(model)
    dtype = problem.target.dtype
    # optimistix stops when every residual and parameter changed by less than
    # atol + rtol |value|. An exact fit's residuals stall at rounding level (eps |b|), so the
    # default atol sits just above it: larger, and a start that is already good on the
    # bright pixels stops before a faint highlight has pinned down rs and h.
    terms, target, weight = problem.terms, problem.target, problem.weight
    if not isinstance(solver, str):  # used as given: its own tolerances (the bound rule reads them too)
        atol = float(getattr(solver, "atol", 0.0))
    rtol = solve_rtol(solver, rtol, dtype)
    if atol is None:
        atol = 100 * float(jnp.finfo(dtype).eps) * problem.weighted_peak
    if loss_scale is not None and not loss_scale > 0:
        raise FitError(f"loss_scale must be positive, got {loss_scale}")
    if loss == "l2":
        loss_scale = 1.0  # unused: least squares has no scale
    elif loss_scale is None:
        counted = np.abs(np.asarray(target)[np.asarray(weight) > 0])
        loss_scale = max(0.01 * float(np.percentile(counted, 99)), 1e-12)
    else:
        loss_scale = loss_scale / problem.scale
    if init is not None:
        theta0 = _check_init(init, mdl)
        theta0[: mdl.num_linear] /= problem.scale  # the solve sees target / scale
    cfg = _config(problem, mdl, solver, loss, rtol, max_steps, verbose)  # the finish's
    plan = _plan(problem, mdl, solver, loss, rtol, max_steps, verbose)  # the solve's
    consts = np.asarray([loss_scale, atol], dtype)
    # The solve's program is compiled (if it is not yet) in a thread while the start is computed here.
    prefetched = _prefetch(plan.cfg, plan.shapes(problem), plan.program)
    if plan.program == "exact":  # no start: the answer is exact (every start reaches it)
        theta0 = None
    elif init is None:
        h = None if start_h is None or not mdl.has_h else jax.device_put(np.asarray(start_h, dtype))
        theta0 = _start(mdl.name, problem, h)  # left on the device: the solve reads it there
    thetas = [theta0]
    if starts > 1 and theta0 is not None:
        rng, theta0 = np.random.default_rng(seed), np.asarray(theta0)
        thetas = [theta0] + [_random_start(mdl, theta0, rng) for _ in range(starts - 1)]
    compile_seconds, run_seconds, outs = 0.0, 0.0, []
    for theta in thetas:
        args = plan.args(problem, theta, consts)
        if prefetched is not None:  # wait for the thread's compile, which `_compiled` then finds
            _, seconds, ended = prefetched.result()
            # Only its part within this call: a solve queued by the ladder (`prefetch_solves`) may have
            # compiled while the rungs before ran, whose own parts count that time already.
            compile_seconds += max(0.0, ended - max(ended - seconds, entered))
            prefetched = None
        compiled, seconds = _compiled(plan.cfg, args, plan.program)
        compile_seconds += seconds
        jax.block_until_ready(theta)  # the start's own time is not the solve's
        t1 = time.perf_counter()
        out = plan.own(jax.tree.map(np.asarray, jax.block_until_ready(compiled(*args))))
        run_seconds += time.perf_counter() - t1
        if plan.program == "solve" and any(_near_bound(out.theta, mdl, _bound_tol(dtype))):  # try the bound (`_finished`)
            finish_args = (terms, target, weight, consts, out.theta, out.result, out.steps)
            compiled, seconds = _compiled(cfg, finish_args, "finish")
            compile_seconds += seconds
            t1 = time.perf_counter()
            out = jax.tree.map(np.asarray, jax.block_until_ready(compiled(*finish_args)))
            run_seconds += time.perf_counter() - t1
        outs.append(out)
    ok = [converged(o) for o in outs]
    good = [o for o, c in zip(outs, ok) if c and np.all(np.isfinite(o.theta))] or outs
    out = min(good, key=lambda o: float(o.loss) if np.isfinite(o.loss) else np.inf)
    agreed = starts if theta0 is None else sum(c and _agree(o.theta, out.theta) for o, c in zip(outs, ok))
    result = diagnose(
        out, mdl, problem, cfg=dict(model=mdl.name, solver=solver_name(solver), loss=loss, **(labels or {})),
        compile_seconds=compile_seconds, run_seconds=run_seconds, setup_seconds=setup_seconds,
        converged=converged(out), message=_message(out), rtol=float(rtol), tolerance=tolerance,
    )
    result = replace(result, starts=starts, starts_agreed=agreed)
    if throw and not result.success:
        raise FitError(f"fit failed: {result.message}")
    return result


def solve_rtol(solver, rtol, dtype) -> float:
    """The relative tolerance a solve stops at: a solver instance's own, else `rtol`, else
    1e-10 (float64) or 1e-6 (float32)."""
    if not isinstance(solver, str):
        return float(getattr(solver, "rtol", 0.0))
    return (1e-10 if dtype == jnp.float64 else 1e-6) if rtol is None else float(rtol)


def _start(model_name: str, problem: Problem, h=None):
    """The default start (`_grid_start`, on the problem's start sample), or the NNLS solution at a
    given `h` (`_linear_start`): batched in fit_many, a stored program for the command line, and
    otherwise compiled once per shape (`_start_compiled`: one the ladder queued, `prefetch_starts`)."""
    name, fun, args = start_program(model_name, problem, h)
    if _batch.active():
        return _batch.batched(name, model_name, fun, args)
    if program_dir() is not None:
        return exported(name, fun, args, static=model_name)(*args)
    return _start_compiled(name, model_name, fun, args)(*args)


def _start_key(name: str, model_name: str, args) -> tuple:
    x64 = bool(jax.dtypes.canonicalize_dtype(np.float64) == np.float64)  # traced in this mode
    return _compile_key((model_name, x64), args, name)


def _start_compiled(name: str, model_name: str, fun, args):
    """The compiled start program for these shapes: cached with the solves (`_COMPILED`), or the one
    the compile thread has queued (waited for)."""
    key = _start_key(name, model_name, args)
    compiled = _COMPILED.lookup(key)
    if compiled is None:
        pending = _PENDING.get(key)
        if pending is not None:
            compiled = pending.result()[0]
        else:  # (the thread may have finished it since the first look)
            compiled = _COMPILED.lookup(key) or _compile_start(key, fun, args)[0]
    return compiled


def _compile_start(key, fun, args):
    start = time.perf_counter()
    compiled = jax.jit(fun, compiler_options=compiler_options()).lower(*args).compile()
    _COMPILED[key] = compiled
    return compiled, time.perf_counter() - start


def prefetch_starts(problem: Problem, models) -> None:
    """Queue in the compile thread the NNLS start at a given h (`_linear_start`) of each of `models`
    on `problem`: the rungs of model selection's ladder that start at the h of the rung below,
    known to be needed once that rung's h is (library use only: the command line stores its
    programs, and `fit_many` batches them)."""
    if _batch.active() or program_dir() is not None:
        return
    h = jax.ShapeDtypeStruct((), problem.target.dtype)  # known once the rung below has run
    for model_name in models:
        name, fun, args = start_program(model_name, problem, h)
        key = _start_key(name, model_name, args)
        if _COMPILED.lookup(key) is None and key not in _PENDING:
            _in_thread(key, lambda fun=fun, args=args, key=key: _compile_start(key, fun, args))


def start_program(model_name: str, problem: Problem, h=None) -> tuple:
    """`(name, fun, args)` of the start `_start` runs (`fun(*args)`)."""
    terms, target, weight = problem.terms, problem.target, problem.weight
    if h is not None:
        return "linear_start", partial(_linear_start, model_name), (terms, target, weight, h)
    if problem.sample is not None and get_model(model_name).has_h:
        return "grid_start", partial(_grid_start, model_name), (terms, *problem.sample)
    return "grid_start", partial(_grid_start, model_name), (terms, target, weight)


@jit(static_argnums=0)
def _grid_start(model_name, terms, target, weight, rows=None):
    return grid_start(get_model(model_name), terms, target, weight, H_GRID, rows)


@jit(static_argnums=0)
def _linear_start(model_name, terms, target, weight, h):
    x, _ = solve_linear(get_model(model_name), terms, target, weight, h)
    return jnp.concatenate([x, h[None]])
