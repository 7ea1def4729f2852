"""Recovery over the catalog of meshes, shadings, specular forms, models and light sets, and
the fitter's precomputed terms against the renderer (split from test_fit.py so that
run_suite.py's two processes share the load)."""

import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp
import fitting
from fitting._model import get_model, predict

from helpers import CATALOG, Case, case_problem, case_scene, case_truth, load_case_mesh, relative_errors


# Every case with the default solver; each other solver on two of the sphere's three cases
# (0: Phong shading, Phong specular, gray, one white light; 1: Gouraud, Blinn, rgb, two
# coloured; 2: flat, Phong, rgb, three mixed), so that every shading, specular form, model
# and light set meets at least two solvers besides LM. A fit's compilations cost 5-10 s of
# the suite's time, a varpro one up to 25 s.
PAIRS = [(c, "lm") for c in CATALOG] + [
    (CATALOG[i], s) for s, cases in (("optimistix-lm", (1, 2)), ("dogleg", (0, 1)), ("gauss-newton", (1, 2)), ("bfgs", (0, 2)), ("varpro", (0, 1)))
    for i in cases
]


@pytest.mark.parametrize("case, solver", PAIRS, ids=lambda x: x.id if isinstance(x, Case) else x)
def test_noise_free_recovery_from_the_default_start(case, solver):
    scene, truth, target = case_problem(case)
    r = fitting.fit(target, scene, shading=case.shading, specular=case.specular, model=case.model, solver=solver)
    assert r.success and r.explained, r.message
    errors = relative_errors(r.params, case_truth(case))
    assert max(errors.values()) <= 1e-10, errors


@pytest.mark.parametrize("shading", dp.SHADINGS)
@pytest.mark.parametrize("two_sided", [False, True])
def test_precomputed_terms_reproduce_the_renderer(shading, two_sided):
    case = Case("torus.obj", shading, "blinn", "rgb", "three-mixed")
    scene, truth, _ = case_problem(case)
    eye = (0.2, 2.5, 1.5)  # sees the inside of the torus, where faces turn away
    scene = case_scene(case, scene.mesh, eye=eye)
    target = dp.render(scene, truth, shading=shading, specular="blinn", two_sided=two_sided)
    r = fitting.fit(target, scene, shading=shading, specular="blinn", model="rgb", two_sided=two_sided, max_steps=1, init=truth,
                    edges="keep")  # every covered pixel: the default leaves out flat shading's ties
    (image,) = r.images()
    np.testing.assert_allclose(image, np.asarray(target), rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("shading", dp.SHADINGS)
@pytest.mark.parametrize("specular", dp.SPECULARS)
@pytest.mark.parametrize("interpolation", dp.INTERPOLATIONS)
@pytest.mark.parametrize("two_sided", [False, True])
def test_terms_and_predict_reproduce_the_renderer_for_every_option(shading, specular, interpolation, two_sided):
    from fitting._terms import shading_terms

    case = Case("torus.obj", shading, specular, "rgb", "three-mixed")
    mesh = load_case_mesh(case)
    if mesh is None:
        pytest.skip(f"{case.mesh} not present")
    scene = case_scene(case, mesh, eye=(0.2, 2.5, 1.5))  # sees faces turned away
    truth = dp.Material(**case_truth(case))
    options = dp.RenderOptions(shading, specular, interpolation, two_sided)
    frags = dp.rasterize(scene)
    pixels = np.flatnonzero(np.asarray(frags.mask))
    model = get_model("rgb")
    rows = predict(model, shading_terms(frags, scene, pixels, options), jnp.asarray(model.theta_from_material(truth)))
    image = np.asarray(dp.render(scene, truth, options)).reshape(-1, 3)[pixels]
    np.testing.assert_allclose(rows, image, rtol=1e-12, atol=1e-13)
