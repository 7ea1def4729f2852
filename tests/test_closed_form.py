"""The closed-form residual, J^T J and J^T r of `fitting._closed_form` against autodiff of a plain formula."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import Case, case_problem

import diffphong as dp
from fitting._closed_form import evaluate, normal_in_y
from fitting._terms import log_base
from fitting._fit import _robust
from fitting._model import MODELS, get_model, to_physical
from fitting._problem import build_problem


def _reference_image(model, terms, theta):
    """`A ra + D rd + rs sum_j C_j B_j^h` per channel, with `jnp.power`: what autodiff sees, no custom rules."""
    c = model.coefficients(theta[: model.num_linear])
    image = terms.ambient * c[0][:, None] + terms.diffuse * c[1][:, None]
    if model.has_h:
        spec = jnp.sum(terms.coef * jnp.power(terms.base, theta[-1])[:, None, :], axis=0)
        image = image + spec * c[2][:, None]
    return image


def _problem(model_name, shading, size=24):
    case = Case("sphere.obj", shading, "phong", "rgb", "two-coloured", size=size)
    scene, truth, target = case_problem(case)
    problem = build_problem(np.asarray(target), scene, shading=shading, specular="phong", interpolation="perspective",
                            two_sided=False, mask=None, weights=None)
    model = get_model(model_name)
    theta = jnp.asarray(model.theta_from_material(dp.Material(ra=0.3, rd=0.5, rs=0.4, h=17.0)))
    theta = theta.at[: model.num_linear].multiply(jnp.linspace(0.8, 1.2, model.num_linear))  # unequal channels
    return model, problem, theta


@pytest.mark.parametrize("shading", dp.SHADINGS)
@pytest.mark.parametrize("model_name", MODELS)
def test_normal_equations_match_jacfwd_of_the_model_image(model_name, shading):
    model, problem, theta = _problem(model_name, shading)
    terms, target, sqrt_w = problem.terms, problem.target, jnp.sqrt(problem.weight)

    def residual(th):
        return (sqrt_w.T * (_reference_image(model, terms, th) - target.T)).reshape(-1)

    jac = jax.jacfwd(residual)(theta)
    r_ref = residual(theta)
    r, gram, grad, image, _ = evaluate(model, terms, target, sqrt_w, theta)
    np.testing.assert_allclose(terms.untile(r).reshape(-1), r_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(image, _reference_image(model, terms, theta), rtol=1e-12, atol=1e-14)
    scale = np.max(np.abs(jac.T @ jac))
    np.testing.assert_allclose(gram, jac.T @ jac, rtol=1e-12, atol=1e-13 * scale)
    np.testing.assert_allclose(grad, jac.T @ r_ref, rtol=1e-12, atol=1e-13 * np.max(np.abs(jac.T @ r_ref)))


@pytest.mark.parametrize("loss", [None, "huber"])
@pytest.mark.parametrize("model_name", ["gray", "rgb"])
def test_the_unweighted_pass_of_a_unit_weight_problem_matches_the_weighted_one(model_name, loss):
    """`sqrt_w=None` (a problem whose counted values all have weight 1, `Problem.unit_weight`)
    gives what the pass with the problem's own weights (1 on the counted rows, 0 on the
    padding) gives: the padding's zero terms and target leave a zero residual there."""
    model, problem, theta = _problem(model_name, "phong", size=25)
    assert problem.unit_weight and problem.rows > problem.num_residuals // 3  # padding rows present
    terms, target = problem.terms, problem.target
    robust = None if loss is None else (lambda r: _robust(r, loss, 0.02))
    weighted = evaluate(model, terms, target, jnp.sqrt(problem.weight), theta, robust)
    unweighted = evaluate(model, terms, target, None, theta, robust)
    for name, a, b in zip(("r", "gram", "grad", "image", "peak"), unweighted, weighted):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-15 * np.max(np.abs(b)), err_msg=name)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_normal_equations_in_solver_coordinates_match_jacfwd(loss):
    model, problem, theta = _problem("gray", "phong")
    terms, target, sqrt_w = problem.terms, problem.target, jnp.sqrt(problem.weight)
    scale = 0.02

    def residual(y):
        r = sqrt_w.T * (_reference_image(model, terms, to_physical(model, y)) - target.T)
        return _robust(r.reshape(-1), loss, scale)

    y = jnp.log(jnp.expm1(theta.at[-1].add(-1.0)))  # softplus^-1 of theta (h - 1 for h)
    jac = jax.jacfwd(residual)(y)
    rho = lambda r, s: _robust(r, loss, s)  # noqa: E731
    r, gram, grad, _ = normal_in_y(model, rho)(y, (terms, target, sqrt_w, scale))
    np.testing.assert_allclose(terms.untile(r).reshape(-1), residual(y), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(gram, jac.T @ jac, rtol=1e-11, atol=1e-13 * np.max(np.abs(jac.T @ jac)))
    np.testing.assert_allclose(grad, jac.T @ residual(y), rtol=1e-11, atol=1e-13 * np.max(np.abs(grad)))


@pytest.mark.parametrize("model_name", MODELS)
def test_nnls_by_channel_blocks_matches_the_joint_enumeration(model_name):
    # The reference: every subset of all the coefficients at once (blocks=None), the exact NNLS
    # before channel blocks; the targets include one whose best fit puts coefficients on 0.
    from fitting._linear import channel_blocks, nnls, normal_equations

    model, problem, _ = _problem(model_name, "phong")
    blocks = channel_blocks(model)
    expected_blocks = {"rgb": 3, "rgb-diffuse": 3}.get(model_name, 1)  # one (ra, rd[, rs]) block per channel
    assert len(blocks) == expected_blocks and sorted(i for b in blocks for i in b) == list(range(model.num_linear))
    rng = np.random.default_rng(1)
    dark = np.asarray(problem.target) * np.array([1.0, 0.2, 0.0]) + 0.3 * rng.random(problem.target.shape)
    diffuse_only = np.array([not n.startswith("rs") for n in model.linear_names])
    solve = jax.jit(nnls, static_argnums=4)
    zeros = 0
    for target in (problem.target, jnp.asarray(dark * (np.asarray(problem.weight) > 0))):
        for h in (1.0, 17.0, 300.0):
            eqs = jax.jit(normal_equations, static_argnums=0)(model, problem.terms, target, problem.weight,
                                                              jnp.asarray(h))
            for allowed in (jnp.ones(model.num_linear, bool), jnp.asarray(diffuse_only)):
                x_ref, rss_ref = solve(*eqs, allowed, None)
                x, rss = solve(*eqs, allowed, blocks)
                np.testing.assert_allclose(x, x_ref, rtol=1e-11, atol=1e-13 * float(np.max(x_ref)))
                np.testing.assert_allclose(rss, rss_ref, rtol=1e-11, atol=1e-15 * float(eqs[2]))
                assert np.all(np.asarray(x) >= 0)
                zeros += int(np.sum(np.asarray(x_ref)[np.asarray(allowed)] == 0))
    assert zeros > 0  # the bounds were active somewhere


@pytest.mark.parametrize("model_name", [m for m in MODELS if get_model(m).has_h])
def test_diffuse_rss_from_the_normal_equations_matches_the_pixel_nnls(model_name):
    # diagnose's best RSS without a specular term comes from J^T J, J^T r and the RSS at the
    # fit, on the host; the reference is the NNLS on the diffuse coefficients' own pass over
    # the pixels. Any theta will do (the model is linear in the coefficients); the second
    # target puts diffuse coefficients on 0.
    from fitting._linear import diffuse_rss, nnls, normal_equations

    model, problem, theta = _problem(model_name, "phong")
    rng = np.random.default_rng(2)
    dark = np.asarray(problem.target) * np.array([1.0, 0.2, 0.0]) + 0.3 * rng.random(problem.target.shape)
    diffuse_only = jnp.asarray([not n.startswith("rs") for n in model.linear_names])
    zeros = 0
    for target in (problem.target, jnp.asarray(dark * (np.asarray(problem.weight) > 0))):
        for at in (theta, theta * np.r_[np.full(model.num_linear, 1.3), 0.5]):
            at = jnp.asarray(at)
            r, jtj, grad, _, _ = evaluate(model, problem.terms, target, jnp.sqrt(problem.weight), at)
            got = diffuse_rss(model, np.asarray(at), np.asarray(jtj), np.asarray(grad), float(jnp.sum(r * r)))
            eqs = normal_equations(model, problem.terms, target, problem.weight, at[-1])
            x, expected = nnls(*eqs, diffuse_only)
            zeros += int(np.sum(np.asarray(x)[np.asarray(diffuse_only)] == 0))
            assert got == pytest.approx(float(expected), rel=1e-12)  # measured: 1.6e-13
    assert zeros > 0  # the bounds were active somewhere


def test_terms_carry_the_log_of_their_base_and_its_powers_are_safe_pow():
    """`Terms.log` (computed with the terms, once per scene) is ln B where B > 0 and
    `LOG_ZERO` elsewhere, padding rows included; its powers are `safe_pow(B, h)` (0 at B = 0,
    with a zero h derivative there: no NaN from 0 * LOG_ZERO) for the h a fit uses."""
    from diffphong._lighting import safe_pow
    from fitting._terms import LOG_ZERO

    _, problem, _ = _problem("gray", "phong", size=25)
    terms = problem.terms
    base, log = np.asarray(terms.base), np.asarray(terms.log)
    assert problem.rows > problem.num_residuals // 3 and np.all(base[:, problem.num_residuals // 3:] == 0)
    assert np.any(base == 0) and np.any(base > 0)
    # XLA's log and NumPy's are different implementations: equal to 1 ulp (measured: 1 of 252 values
    # differs, by 1.6e-16 relative, on an AMD EPYC), not bitwise.
    np.testing.assert_allclose(log[base > 0], np.log(base[base > 0]), rtol=2 * np.finfo(np.float64).eps, atol=0)
    assert np.all(log[base == 0] == LOG_ZERO)
    taken = terms.take(jnp.arange(0, problem.rows, 7))
    np.testing.assert_array_equal(taken.log, log[:, ::7])
    logb = log_base(terms)
    for h in (1.0, 35.0, 1000.0):
        np.testing.assert_allclose(logb.power(h), safe_pow(terms.base, h), rtol=1e-15, atol=0)
        slope = jax.jvp(lambda a: logb.power(a), (jnp.asarray(h),), (jnp.asarray(1.0),))[1]
        assert np.all(np.isfinite(slope)) and np.all(np.asarray(slope)[base == 0] == 0)
