"""Lights fitted with the material (issue 26): `fit(..., free=..., priors=...)`.

Most fits here are of one scene, model and size, so that the joint solve compiles once for them (the
free parameters are data to it, `fitting._lights.Layout`); the shadowed scene is fitted at three sizes."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp
import fitting
from fitting import _lights
from fitting._model import get_model

from helpers import DATA

MATERIAL = dp.Material(ra=0.2, rd=(0.6, 0.45, 0.3), rs=0.4, h=25.0)
LIGHTS = np.array([[2.0, 2.5, 3.0], [-2.5, 1.0, 2.0]])
INTENSITY = np.array([[1.0, 0.95, 0.9], [0.4, 0.45, 0.5]])
# The target's lights: each moved by 10-15 degrees, the second's intensity scaled by 1.2.
MOVED = np.array([[2.6, 2.0, 2.9], [-2.3, 1.6, 2.2]])
SIZE = 40


def _scene(position=LIGHTS, intensity=INTENSITY, ambient=0.15) -> dp.Scene:
    mesh = dp.load_mesh(DATA / "sphere.obj")
    camera = dp.Camera.look_at(eye=(0.0, 0.4, 3.0), target=(0.0, 0.0, 0.0), fov_y=40.0, width=SIZE, height=SIZE)
    return dp.Scene(mesh, camera, dp.PointLights(position, intensity), ambient)


def _target(scene, noise=0.0, seed=0):
    image = np.asarray(dp.render(scene, MATERIAL, shading="phong"))
    return image + noise * np.random.default_rng(seed).standard_normal(image.shape) * image.max()


def _fit(target, scene=None, **kw):
    return fitting.fit(target, _scene() if scene is None else scene, shading="phong", specular="phong", model="rgb", **kw)


def _positions(r) -> np.ndarray:
    return np.array([[r.params[f"lights[{i}].position_{c}"] for c in "xyz"] for i in range(2)])


def test_positions_and_an_intensity_are_recovered_with_the_other_as_the_reference():
    """Self-consistency (float64, noise-free): both lights moved, the second's intensity off by 20%,
    light 0's intensity the scale reference: everything back to 1e-8, and the fitted scene carries it."""
    truth = _scene(MOVED, INTENSITY * [[1.0], [1.2]])
    r = _fit(_target(truth), free=("lights.position", "lights[1].intensity"))
    assert r.success, r.message
    assert r.explained is not False
    assert np.max(np.abs(_positions(r) - MOVED) / np.abs(MOVED)) < 1e-8
    fitted = np.array([r.params[f"lights[1].intensity_{c}"] for c in "rgb"])
    assert np.max(np.abs(fitted / (1.2 * INTENSITY[1]) - 1)) < 1e-8
    for name, want in (("ra", 0.2), ("rd", (0.6, 0.45, 0.3)), ("rs", 0.4)):
        got = np.array([r.params[f"{name}_{c}"] for c in "rgb"])
        assert np.max(np.abs(got / np.asarray(want) - 1)) < 1e-8, name
    assert r.params["h"] == pytest.approx(25.0, rel=1e-8)
    assert all(r.identifiable.values()) and all(np.isfinite(list(r.stderr.values())))
    assert np.allclose(np.asarray(r.scene.lights.position), MOVED, rtol=1e-8)
    assert np.array_equal(np.asarray(r.scene.lights.intensity[0]), INTENSITY[0])  # not free: as given
    # the scene's lights do not explain this target: the same fit without free says so
    assert not _fit(_target(truth)).success


def test_every_intensity_free_leaves_one_scale_the_fit_names_and_a_prior_pins():
    truth = _scene(intensity=INTENSITY * 1.3)  # both lights 30% brighter: rd and rs look 30% larger
    target = _target(truth, noise=0.005)
    r = _fit(target, free="lights.intensity")
    assert not r.success
    assert "common scale" in r.message and "give it a prior" in r.message
    assert "rd * lights[0].intensity" in r.options["identified"]
    assert "lights[1].intensity / lights[0].intensity" in r.options["identified"]
    assert not r.identifiable["rd_r"] and not r.identifiable["lights[1].intensity_r"]
    assert np.isinf(r.stderr["rd_r"])
    # held at the scene's value, light 0 fixes the scale: rd comes out 1.3 x the truth, and the ratio of
    # the intensities (an identified product) is the truth's
    assert r.params["rd_r"] == pytest.approx(0.6 * 1.3, rel=2e-2)
    fitted = np.array([r.params[f"lights[1].intensity_{c}"] for c in "rgb"])
    assert np.allclose(fitted, INTENSITY[1], rtol=2e-2)  # 1.3 I1 x (I0 / 1.3 I0)
    # a prior on light 0's intensity (its true value, 2%) pins the scale
    pinned = _fit(target, free="lights.intensity", priors={"lights[0].intensity": (INTENSITY[0] * 1.3, 0.02)})
    assert pinned.success, pinned.message
    assert "identified" not in pinned.options
    assert pinned.params["rd_r"] == pytest.approx(0.6, rel=5e-2)
    # the data say nothing of the common scale: its posterior is the prior's (2% of 1.3)
    assert pinned.stderr["lights[0].intensity_r"] == pytest.approx(0.02, rel=0.1)


def test_a_prior_adds_its_precision_to_the_information():
    """Priors change the covariance as the formula says: with the same data, the posterior covariance
    is (C^-1 + diag(1/sigma^2))^-1 for C the covariance without the prior (1% white noise)."""
    truth = _scene(MOVED)
    target = _target(truth, noise=0.01, seed=3)
    free = ("lights[0].position",)
    scene = _scene(MOVED + [[0.05], [0.0]])  # light 0 near the truth: both fits end about where C is taken
    plain = _fit(target, scene, free=free)
    sigma = np.array([0.02, 0.05, 0.01])
    prior = _fit(target, scene, free=free, priors={"lights[0].position": (MOVED[0], sigma)})
    assert plain.success and prior.success, (plain.message, prior.message)
    names = plain.names
    se = np.array([plain.stderr[n] for n in names])
    cov = plain.correlation * np.outer(se, se)
    add = np.zeros(len(names))
    add[[names.index(f"lights[0].position_{c}") for c in "xyz"]] = 1 / sigma**2
    want = np.sqrt(np.diag(np.linalg.inv(np.linalg.inv(cov) + np.diag(add))))
    got = np.array([prior.stderr[n] for n in names])
    assert np.allclose(got, want, rtol=0.03), (got, want)
    assert np.all(got <= se * 1.01)  # and a prior never widens an interval
    # without a prior the position's standard error is set by the data alone, and it is the truth's spread
    err = np.array([plain.params[f"lights[0].position_{c}"] for c in "xyz"]) - MOVED[0]
    assert np.all(np.abs(err) < 5 * se[[names.index(f"lights[0].position_{c}") for c in "xyz"]])


@pytest.mark.parametrize("shading, specular, two_sided, views", [
    ("phong", "phong", False, 1), ("phong", "blinn", False, 1), ("gouraud", "phong", False, 1),
    ("flat", "blinn", True, 1), ("phong", "phong", True, 2)])
def test_the_joint_residual_is_the_fits_model_image_with_the_derivatives_of_finite_differences(
        shading, specular, two_sided, views):
    """The joint solve's model image (the rows' frames computed once, each light's terms from them)
    is the fit's own model image of the scene's terms; its forward-mode derivatives in every lighting
    component (positions, intensities, ambient) and the material match central differences; with
    falloff, both specular forms, each shading, two-sided shading and two views."""
    scene = dp.Scene(_scene().mesh, _scene().camera, dp.PointLights(LIGHTS, INTENSITY, (1.0, 0.1, 0.05)), 0.15)
    other = dp.Scene(scene.mesh, dp.Camera.look_at(eye=(1.5, 0.8, 2.5), target=(0.0, 0.0, 0.0), fov_y=40.0,
                                                   width=SIZE - 8, height=SIZE), scene.lights, scene.ambient)
    scenes = [scene, other][:views]
    targets = [np.asarray(dp.render(s, MATERIAL, shading=shading, specular=specular, two_sided=two_sided))
               for s in scenes]
    problem = fitting._problem.build_problem(targets, scenes, shading=shading, specular=specular,
                                             interpolation="perspective", two_sided=two_sided, mask=None, weights=None)
    _, rows = _lights._rows_of(problem)
    options = dp.RenderOptions(shading, specular, two_sided=two_sided)
    model = get_model("rgb")
    theta = jnp.asarray(model.theta_from_material(MATERIAL) / np.r_[np.full(9, problem.scale), 1.0])
    full = jnp.asarray(_lights._full(scene))
    data = (*rows, (None,) * views)
    frames = _lights._frames(options, data)
    image = jax.jit(lambda x: _lights._image_rows(model, options, data, frames, x[:10], x[10:]))
    tangent_of = jax.jit(lambda x, e: jax.jvp(image, (x,), (e,))[1])
    x = jnp.concatenate([theta, full])
    whole = fitting._model.model_image(model, problem.terms, theta).T
    assert float(jnp.max(jnp.abs(image(x) - whole))) <= 1e-12 * float(jnp.max(jnp.abs(whole)))
    for i in range(x.size):
        e = jnp.zeros_like(x).at[i].set(1.0)
        step = 1e-6 * max(1.0, abs(float(x[i])))
        fd = (image(x + step * e) - image(x - step * e)) / (2 * step)
        assert float(jnp.max(jnp.abs(tangent_of(x, e) - fd))) <= 1e-6 * max(1.0, float(jnp.max(jnp.abs(fd)))), i
    # The solve's normal equations (tile by tile over the rows, the Gram matrix once for the three
    # channels where the weights are one column) are J^T J and J^T r of the dense Jacobian, off the truth.
    if shading == "phong" and views == 1:
        return  # (Gouraud's and two views' suffice: the products do not depend on the shading)
    layout = (jnp.zeros(full.size), jnp.eye(full.size))  # (base, tie): every slot free
    moved = x.at[10 + 1].add(0.3).at[3].add(-0.05)
    for sqrt_w in (jnp.sqrt(problem.weight), jnp.sqrt(problem.weight)[:, :1]):
        def residual(y):
            return (sqrt_w * (image(y) - problem.target)).T.reshape(-1)

        jac, r = jax.jacfwd(residual)(moved), residual(moved)
        _, _, jtj, jtr = jax.jit(lambda y, w: _lights._data_normal(model, options, data, frames, problem.target, w,
                                                                   layout, y[:10], y[10:]))(moved, sqrt_w)
        assert np.allclose(jtj, jac.T @ jac, rtol=1e-10, atol=1e-10 * float(jnp.max(jnp.abs(jtj))))
        assert np.allclose(jtr, jac.T @ r, rtol=1e-10, atol=1e-10 * float(jnp.max(jnp.abs(jtr))))
    if shading == "phong":  # Phong's normal equations loop over the tiles that hold rows: here more than one
        assert int(rows[5]) > 1, int(rows[5])


def test_the_rows_a_visibility_change_reaches_are_found_per_shading():
    """`_lights._flipped`, by hand on two views: Phong rows at their pixel, flat rows at their face,
    Gouraud rows at any corner of their face (front or back)."""
    faces = [np.array([[0, 1, 2], [2, 3, 0], [3, 4, 5]])] * 2
    # rows: (scenes, sizes, face, local, view_of, tiles); 5 rows, the last padding
    face, local, view_of = np.array([0, 1, 2, 2, 0]), np.array([7, 8, 9, 4, 7]), np.array([0, 0, 0, 1, -1])
    rows = (None, None, face, local, view_of, None)
    canvas = np.zeros((2, 12), bool)
    moved = canvas.copy()
    moved[1, 8] = True  # view 0's pixel 8 (row 1) for light 1
    assert _lights._flipped([moved, canvas], [canvas, canvas], rows, "phong", faces).tolist() == [0, 1, 0, 0, 0]
    per_face = np.zeros((2, 3), bool)
    changed = per_face.copy()
    changed[0, 2] = True  # face 2 for light 0: rows 2 (view 0) and 3 (view 1), when both views change
    assert _lights._flipped([changed, changed], [per_face, per_face], rows, "flat", faces).tolist() == [0, 0, 1, 1, 0]
    front = np.zeros((2, 6), bool)
    vertex = front.copy()
    vertex[1, 2] = True  # vertex 2: a corner of faces 0 and 1, not of face 2
    got = _lights._flipped([(vertex, None), (front, None)], [(front, None), (front, None)], rows, "gouraud", faces)
    assert got.tolist() == [1, 1, 0, 0, 0]
    back = (front, vertex)  # two-sided: the back's visibility counts too
    got = _lights._flipped([back, back], [(front, front), (front, front)], rows, "gouraud", faces)
    assert got.tolist() == [1, 1, 0, 0, 0]


def test_a_joint_fit_builds_its_problem_once_and_a_later_fit_reads_its_target_again(monkeypatch):
    """The fit with the scene's lights and the joint fit share one problem (`_problem.one_call`), and
    only within one call: a target changed in place before the next fit is read again."""
    built = []
    build = fitting._problem._build_problem
    monkeypatch.setattr(fitting._problem, "_build_problem", lambda *a, **k: built.append(1) or build(*a, **k))
    target, scene = _target(_scene(MOVED)), _scene()
    first = _fit(target, scene, free="lights.position")
    assert len(built) == 1 and first.success, first.message
    target *= 1.5  # the same array, brighter: a study reusing its buffer
    second = _fit(target, scene, free="lights.position")
    assert len(built) == 2 and second.params["rd_r"] == pytest.approx(1.5 * first.params["rd_r"], rel=1e-6)


def test_auto_frees_nothing_where_the_scenes_lights_explain_the_target():
    target = _target(_scene(), noise=0.002)
    r = fitting.fit(target, _scene(), shading="phong", specular="phong", free="lights.position")
    assert r.success, r.message
    assert r.options["free"] == () and "explain the target" in r.options["free_selected"]
    assert not any(n.startswith("lights") for n in r.params)


@pytest.mark.parametrize("free, priors, match", [
    ("lights.color", None, "not a scene parameter"),
    ("lights[2].position", None, "has 2 light"),
    (("lights[0].position",), {"lights[0].position": 0.0}, "positive and finite"),
    (("lights[0].position",), {"lights[1].position": 0.1}, "is not free"),
    (("lights[0].intensity",), {"lights[0].intensity": (-1.0, 0.1)}, ">= 0"),
    ((), {"ambient": 0.1}, "free names no parameter"),
    (("ambient",), [("ambient", 0.1)], "must be a dict"),
])
def test_bad_free_parameters_and_priors_are_refused_before_any_fit(free, priors, match):
    with pytest.raises(fitting.FitError, match=match):
        _fit(np.zeros((SIZE, SIZE, 3)), free=free, priors=priors)


SCENE_FILE = """ambient = 0.15
[mesh]
path = "{mesh}"
[camera]
eye = [0.0, 0.4, 3.0]
target = [0.0, 0.0, 0.0]
fov_y = 40.0
width = {size}
height = {size}
[[lights]]
position = [2.0, 2.5, 3.0]
intensity = [1.0, 0.95, 0.9]
position_sigma = 0.5
[[lights]]
position = [-2.5, 1.0, 2.0]
intensity = [0.4, 0.45, 0.5]
[render]
shading = "phong"
specular = "phong"
"""


def test_the_command_line_frees_lights_takes_the_files_sigmas_and_writes_a_scene_that_refits_the_same(tmp_path, capsys):
    from diffphong._cli import main

    source = tmp_path / "scene.toml"
    source.write_text(SCENE_FILE.format(mesh=(DATA / "sphere.obj").as_posix(), size=SIZE))
    target = tmp_path / "target.exr"
    dp.write_image(target, _target(_scene(np.array([MOVED[0], LIGHTS[1]]))).astype(np.float32), bits=32)
    out, result = tmp_path / "fitted.toml", tmp_path / "fit.json"
    # bad input: exit 2, nothing written
    assert main(["fit", str(target), "--scene", str(source), "--free", "lights.colour", "--scene-out", str(out)]) == 2
    assert "not a scene parameter" in capsys.readouterr().err and not out.exists()
    assert main(["fit", str(target), "--scene", str(source), "--free", "ambient", "--prior", "ambient=0"]) == 2
    assert "positive and finite" in capsys.readouterr().err
    code = main(["fit", str(target), "--scene", str(source), "--model", "rgb", "--free", "lights[0].position",
                 "--scene-out", str(out), "--json", str(result)])
    text = capsys.readouterr().out
    assert code == 0, text
    fitted = json.loads(result.read_text())
    assert fitted["options"]["priors"] == {"lights[0].position": [list(LIGHTS[0]), [0.5] * 3]}  # the file's sigma
    got = np.array([fitted["params"][f"lights[0].position_{c}"] for c in "xyz"])
    assert np.allclose(got, MOVED[0], rtol=1e-5)  # a float32 target
    assert "lights[0].position_x" in text
    written = dp.load_scene(out)
    assert np.array_equal(np.asarray(written.scene.lights.position[0]), got)  # every digit back
    assert written.priors["lights[0].position"].tolist() == [0.5] * 3
    again = fitting.fit(str(target), written.scene, written.options, model="rgb")
    assert again.success, again.message
    for name in ("ra_r", "rd_g", "rs_b", "h"):
        assert again.params[name] == pytest.approx(fitted["params"][name], rel=1e-6)


@pytest.mark.parametrize("size", [40, 64, 96])
def test_cast_shadows_are_cast_again_between_solves_until_they_settle(size):
    """A shadowed target (a sphere on a plane, `benchmarks lights`' scene) whose two lights are both
    moved by ~0.4: each solve holds the shadows of its start's lights, so the first ends far off the
    truth (light 1 at x = -0.75 for -1.8 at 64²); cast again from the fitted lights, with the rows
    weighed down by their last residuals while the shadows move (8 solves without that reweighting
    left 7 pixels' visibility wrong at 64²: measured), the shadows settle and a last plain solve
    recovers both lights exactly. Once at most 1% of the rows flip in a solve, those (on a shadow's
    edge) are left out: without that, at 96² (and at 256², the benchmark's size) a few rows flipped
    back and forth until the rounds ran out, 9% off at 96²; and at 40² the 8th solve settled with no
    solve left to weigh the rows as given (measured)."""
    from benchmarks.lights import SHADOW_LIGHTS, SHADOW_MOVED, _shadow_scene

    truth, scene = _shadow_scene(size, SHADOW_MOVED), _shadow_scene(size, SHADOW_LIGHTS)
    target = np.asarray(dp.render(truth, MATERIAL, shading="phong", shadows=True))
    r = fitting.fit(target, scene, shading="phong", specular="phong", model="rgb", shadows=True, free="lights.position")
    assert r.success, r.message
    assert 3 <= r.options["shadow_rounds"] <= _lights.SHADOW_ROUNDS + 1 and r.options["shadows_settled"]
    assert r.options["shadow_edge_rows"] <= 0.01 * r.num_residuals / 3
    got = np.array([[r.params[f"lights[{i}].position_{c}"] for c in "xyz"] for i in range(2)])
    assert np.max(np.abs(got / SHADOW_MOVED - 1)) < 1e-8
    assert r.params["h"] == pytest.approx(25.0, rel=1e-8)
