"""Distance falloff `1 / (kc + kl d + kq d^2)` per light (issue 25, item 1): by hand, in the fit, the
scene file, the command line and the bad input it rejects. OpenGL's attenuation: tests/test_bench.py."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import diffphong as dp
import fitting

from test_scene_file import load_error, write_scene

EYE = np.array([0.0, 0.0, 3.0])
CORNERS = np.array([[-1.0, -1.0, 0.0], [2.0, -1.0, 0.0], [-1.0, 2.0, 0.0]])  # centroid at the origin
LIGHT, INTENSITY = np.array([1.0, 0.5, 2.0]), np.array([0.9, 0.8, 0.7])
ATTENUATION = np.array([0.5, 0.2, 0.1])
AMBIENT, RA, RD, RS, H = 0.1, 0.2, np.array([0.6, 0.5, 0.4]), 0.3, 10.0


def _by_hand(point: np.ndarray) -> np.ndarray:
    """The seed's formula with falloff at a point of the plane z = 0 (normal +z), written out."""
    n = np.array([0.0, 0.0, 1.0])
    to_light = LIGHT - point
    d = np.linalg.norm(to_light)
    l_, e = to_light / d, (EYE - point) / np.linalg.norm(EYE - point)
    r = 2 * np.dot(n, l_) * n - l_
    reach = 1 / (ATTENUATION[0] + ATTENUATION[1] * d + ATTENUATION[2] * d * d)
    return AMBIENT * RA + INTENSITY * reach * (RD * max(np.dot(n, l_), 0) + RS * max(np.dot(r, e), 0) ** H)


def _scene(attenuation=ATTENUATION) -> dp.Scene:
    mesh = dp.Mesh(CORNERS, np.array([[0, 1, 2]]))
    camera = dp.Camera.look_at(eye=EYE, target=(0, 0, 0), fov_y=60, width=33, height=33)
    return dp.Scene(mesh, camera, dp.PointLights(LIGHT[None], INTENSITY[None], attenuation), AMBIENT)


MATERIAL = dict(ra=RA, rd=RD, rs=RS, h=H)


def test_every_shading_matches_the_formula_by_hand():
    """The centre pixel (the origin: the triangle's centroid, barycentrics 1/3 each) in each mode:
    Phong and flat shade the origin itself, Gouraud averages the model at the three corners."""
    scene, material = _scene(), dp.Material(**MATERIAL)
    expected = {"phong": _by_hand(np.zeros(3)), "flat": _by_hand(np.zeros(3)),
                "gouraud": np.mean([_by_hand(c) for c in CORNERS], axis=0)}
    for shading, want in expected.items():
        image = np.asarray(dp.render(scene, material, shading=shading))
        assert image[16, 16] == pytest.approx(want, rel=1e-12, abs=1e-14), shading
    # the falloff is really there: without it the centre is brighter by (kc + kl d + kq d^2) - ...
    plain = np.asarray(dp.render(_scene((1.0, 0.0, 0.0)), material, shading="phong"))[16, 16]
    d = np.linalg.norm(LIGHT)
    lit = (plain - AMBIENT * RA) / (ATTENUATION @ [1, d, d * d])
    assert lit + AMBIENT * RA == pytest.approx(expected["phong"], rel=1e-12)


def test_the_default_is_no_falloff_and_a_shared_triple_applies_to_every_light():
    lights = dp.PointLights([[1.0, 2.0, 3.0], [0.0, 0.0, 4.0]], 1.0)
    assert np.array_equal(np.asarray(lights.attenuation), [[1.0, 0.0, 0.0]] * 2)
    shared = dp.PointLights([[1.0, 2.0, 3.0], [0.0, 0.0, 4.0]], 1.0, (0.0, 0.0, 1.0))
    assert np.array_equal(np.asarray(shared.attenuation), [[0.0, 0.0, 1.0]] * 2)
    f32 = dp.PointLights(np.float32([[1.0, 2.0, 3.0]]), 1.0, (0.0, 0.5, 1.0))
    assert f32.attenuation.dtype == np.float32  # a float32 scene renders in float32


@pytest.mark.parametrize("bad, words", [
    ((0.0, 0.0, 0.0), ["not be all 0", "inverse-square"]),
    ((1.0, -0.1, 0.0), ["finite and >= 0"]),
    ((1.0, np.inf, 0.0), ["finite and >= 0"]),
    ((1.0, 0.0), ["shape (3,)", "(2, 3)"]),
    ("strong", ["must be numbers"]),
])
def test_bad_attenuation_is_rejected_with_its_reason(bad, words):
    with pytest.raises(dp.LightError) as info:
        dp.PointLights([[1.0, 2.0, 3.0], [0.0, 0.0, 4.0]], 1.0, bad)
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_gradients_of_the_falloff_and_the_light_position_match_finite_differences():
    scene, material = _scene(), dp.Material(**MATERIAL)

    def image_sum(attenuation, position):
        lights = dp.PointLights(position, scene.lights.intensity, attenuation)
        return jnp.sum(dp.render(dp.Scene(scene.mesh, scene.camera, lights, scene.ambient), material, shading="phong"))

    check_grads(image_sum, (jnp.asarray(ATTENUATION), jnp.asarray(LIGHT[None])), order=1, modes=["rev"],
                atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("shading", ["gouraud", "phong"])
def test_a_fit_with_falloff_recovers_the_material_and_without_it_is_flagged(shading):
    """Inverse-square lights on the bundled default scene: fitted with the scene's falloff, the material
    comes back; fitted as if the light did not fall off, the verdict calls it a misfit."""
    scene, material, *_ = dp.load_scene(dp.DEFAULT_SCENE)
    lights = scene.lights
    physical = dp.Scene(scene.mesh, scene.camera, dp.PointLights(lights.position, 25 * lights.intensity, (0, 0, 1)),
                        scene.ambient)
    target = np.asarray(dp.render(physical, material, shading=shading))
    r = fitting.fit(target, physical, shading=shading, model="rgb")
    assert r.success, r.message
    truth = material.to_dict()
    assert r.params["h"] == pytest.approx(truth["h"], rel=1e-7)
    assert r.params["rd_r"] == pytest.approx(truth["rd"][0], rel=1e-7)
    wrong = dp.Scene(scene.mesh, scene.camera, dp.PointLights(lights.position, lights.intensity), scene.ambient)
    miss = fitting.fit(target, wrong, shading=shading, model="rgb")
    assert not miss.success and not miss.explained, miss.message


def test_scene_file_attenuation_top_level_and_per_light(tmp_path):
    path = write_scene(tmp_path, top="attenuation = [0.0, 0.0, 1.0]",
                       extra="[[lights]]\nposition = [0.0, 1.0, 3.0]\nattenuation = [1.0, 0.5, 0.0]")
    got = np.asarray(dp.load_scene(path).scene.lights.attenuation)
    assert np.array_equal(got, [[0.0, 0.0, 1.0], [1.0, 0.5, 0.0]])
    assert np.array_equal(np.asarray(dp.load_scene(write_scene(tmp_path)).scene.lights.attenuation), [[1.0, 0.0, 0.0]])


@pytest.mark.parametrize("kwargs, words", [
    ({"light": "position = [1.0, 2.0, 3.0]\nattenuation = [0.0, 0.0, 0.0]"}, ["lights[0].attenuation", "all 0"]),
    ({"light": "position = [1.0, 2.0, 3.0]\nattenuation = [1.0, 2.0]"}, ["lights[0].attenuation must be"]),
    ({"top": "attenuation = [1.0, -1.0, 0.0]"}, [": attenuation (kc, kl, kq)", ">= 0"]),  # the top-level key
])
def test_scene_file_bad_attenuation_names_the_key(tmp_path, kwargs, words):
    message = load_error(write_scene(tmp_path, **kwargs))
    for word in words:
        assert word in message, (word, message)


def test_command_line_attenuation_overrides_the_file(tmp_path):
    from diffphong._cli import main

    path = write_scene(tmp_path, extra="[material]\nra = 0.1\nrd = 0.6\nrs = 0.3\nh = 20.0")
    plain, dim = tmp_path / "plain.exr", tmp_path / "dim.exr"
    assert main(["render", str(path), "-o", str(plain)]) == 0
    assert main(["render", str(path), "-o", str(dim), "--attenuation", "0,0,1"]) == 0
    a, b = dp.read_image(plain), dp.read_image(dim)
    lit = a.max(axis=-1) > 0.1
    ratio = b[lit] / a[lit]  # the light at (1, 2, 3) is 2.5-4.2 from the sphere: 1/d^2 in [0.06, 0.16]
    assert ratio.min() > 0.05 and ratio.max() < 0.2
    assert main(["render", str(path), "-o", str(tmp_path / "x.exr"), "--attenuation", "1,0"]) == 2
    assert not (tmp_path / "x.exr").exists() and not (tmp_path / "y.exr").exists()
    assert main(["render", str(path), "-o", str(tmp_path / "y.exr"), "--attenuation", "0,0,0"]) == 2
    assert not (tmp_path / "y.exr").exists()


def test_command_line_fit_takes_the_attenuation(tmp_path):
    """`diffphong fit --attenuation` fits with the given falloff: the dimmed render is explained with it."""
    import json

    from diffphong._cli import main

    path = write_scene(tmp_path, extra="[material]\nra = 0.1\nrd = 0.6\nrs = 0.3\nh = 20.0")
    dim = tmp_path / "dim.exr"
    assert main(["render", str(path), "-o", str(dim), "--attenuation", "0,0,1"]) == 0
    out = tmp_path / "fit.json"
    assert main(["fit", str(dim), "--scene", str(path), "--attenuation", "0,0,1", "--model", "gray",
                 "--json", str(out), "--quiet"]) == 0
    got = json.loads(out.read_text())
    assert got["params"]["rd"] == pytest.approx(0.6, rel=1e-4) and got["params"]["h"] == pytest.approx(20, rel=1e-3)
