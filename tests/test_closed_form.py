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


def _problem(model_name, shading):
    case = Case("sphere.obj", shading, "phong", "rgb", "two-coloured", size=24)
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
    r, gram, grad, image, _ = evaluate(model, terms, log_base(terms), target, sqrt_w, theta)
    np.testing.assert_allclose(r.reshape(-1), r_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(image, _reference_image(model, terms, theta), rtol=1e-12, atol=1e-14)
    scale = np.max(np.abs(jac.T @ jac))
    np.testing.assert_allclose(gram, jac.T @ jac, rtol=1e-12, atol=1e-13 * scale)
    np.testing.assert_allclose(grad, jac.T @ r_ref, rtol=1e-12, atol=1e-13 * np.max(np.abs(jac.T @ r_ref)))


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
    r, gram, grad = normal_in_y(model, rho)(y, (terms, log_base(terms), target, sqrt_w, scale))
    np.testing.assert_allclose(r.reshape(-1), residual(y), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(gram, jac.T @ jac, rtol=1e-11, atol=1e-13 * np.max(np.abs(jac.T @ jac)))
    np.testing.assert_allclose(grad, jac.T @ residual(y), rtol=1e-11, atol=1e-13 * np.max(np.abs(grad)))
