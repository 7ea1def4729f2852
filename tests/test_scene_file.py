import pathlib
import textwrap

import numpy as np
import pytest

import diffphong as dp
from diffphong._scene_file import load_scene

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
SCENES = DATA / "scenes"
SPHERE = (DATA / "meshes" / "sphere.obj").as_posix()

MINIMAL = {
    "mesh": f'path = "{SPHERE}"',
    "camera": "eye = [0.0, 0.0, 3.0]\ntarget = [0.0, 0.0, 0.0]\nwidth = 32\nheight = 24",
    "light": "position = [1.0, 2.0, 3.0]",
}


def write_scene(tmp_path, top="", mesh=None, camera=None, light=None, extra="", name="scene.toml"):
    """A scene file from MINIMAL with some tables replaced; `None` keeps the minimal table."""
    parts = [top]
    if mesh is not False:
        parts.append("[mesh]\n" + (MINIMAL["mesh"] if mesh is None else mesh))
    if camera is not False:
        parts.append("[camera]\n" + (MINIMAL["camera"] if camera is None else camera))
    if light is not False:
        parts.append("[[lights]]\n" + (MINIMAL["light"] if light is None else light))
    parts.append(textwrap.dedent(extra))
    path = tmp_path / name
    path.write_text("\n".join(parts) + "\n")
    return path


def load_error(path) -> str:
    with pytest.raises(dp.SceneFileError) as info:
        load_scene(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    assert isinstance(info.value, dp.DiffPhongError)
    return message


def test_default_scene_values():
    loaded = load_scene(dp.DEFAULT_SCENE)
    scene, cam = loaded.scene, loaded.scene.camera
    np.testing.assert_allclose(cam.eye, [0.0, 0.8, 3.2])
    np.testing.assert_allclose(cam.target, [0.0, 0.0, 0.0])
    assert (cam.width, cam.height, cam.projection, float(cam.fov_y)) == (256, 256, "perspective", 40.0)
    np.testing.assert_allclose(scene.lights.position, [[2.5, 2.5, 3.5], [-3.0, 0.5, 1.5]])
    np.testing.assert_allclose(scene.lights.intensity, [[1.0, 0.85, 0.7], [0.25, 0.3, 0.45]])
    np.testing.assert_allclose(scene.ambient, [0.1] * 3)
    assert loaded.material.to_dict() == {"ra": 0.25, "rd": [0.7, 0.45, 0.3], "rs": 0.6, "h": 35.0}
    assert loaded.options.as_dict() == {"shading": "phong", "specular": "phong", "interpolation": "perspective",
                              "two_sided": False, "shadows": False}
    assert loaded.path == dp.DEFAULT_SCENE
    assert loaded.mesh_path.resolve() == (dp.DEFAULT_SCENE.parent / "sphere.obj").resolve()
    # The package's copy of the generated sphere is the repository's (data/make_meshes.py writes both).
    assert loaded.mesh_path.read_bytes() == (DATA / "meshes" / "sphere.obj").read_bytes()
    assert scene.mesh.num_faces == dp.load_mesh(DATA / "meshes" / "sphere.obj").num_faces


def test_cylinder_scene_uses_creases():
    loaded = load_scene(SCENES / "cylinder.toml")
    smooth = dp.load_mesh(DATA / "meshes" / "cylinder.obj")
    assert loaded.scene.mesh.num_vertices > smooth.num_vertices  # split at the cap edges
    assert loaded.options == dp.RenderOptions(shading="gouraud", specular="phong")


def test_relative_mesh_path_and_optional_parts(tmp_path):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "ball.obj").write_bytes(pathlib.Path(SPHERE).read_bytes())
    (tmp_path / "scenes").mkdir()
    path = write_scene(tmp_path / "scenes", mesh='path = "../meshes/ball.obj"\nnormalize = true',
                       light="position = [1.0, 2.0, 3.0]\nintensity = 0.5")
    loaded = load_scene(path)
    assert loaded.material is None and loaded.options == dp.RenderOptions()
    assert loaded.mesh_path.resolve() == (tmp_path / "meshes" / "ball.obj").resolve()
    np.testing.assert_allclose(loaded.scene.lights.intensity, [[0.5] * 3])
    np.testing.assert_allclose(loaded.scene.ambient, 0.0)
    r = np.linalg.norm(np.asarray(loaded.scene.mesh.vertices), axis=1)
    assert abs(r.max() - 1.0) < 1e-12


def test_orthographic_and_rgb_ambient(tmp_path):
    cam = MINIMAL["camera"] + '\nprojection = "orthographic"\northo_height = 3.0'
    loaded = load_scene(write_scene(tmp_path, top="ambient = [0.1, 0.2, 0.3]", camera=cam))
    assert loaded.scene.camera.projection == "orthographic"
    assert float(loaded.scene.camera.ortho_height) == 3.0
    np.testing.assert_allclose(loaded.scene.ambient, [0.1, 0.2, 0.3])


def test_missing_and_unreadable_files(tmp_path):
    assert "cannot read" in load_error(tmp_path / "nope.toml")
    assert "cannot read" in load_error(tmp_path)  # a folder
    bad = tmp_path / "binary.toml"
    bad.write_bytes(b"\xff\xfe\x00")
    assert "UTF-8" in load_error(bad)


def test_toml_syntax_error_names_the_line(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text('[mesh]\npath = "a.obj"\n[camera\neye = [0, 0, 1]\n')
    message = load_error(path)
    assert "TOML syntax error" in message and "line 3" in message


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"mesh": False}, "[mesh]"),
        ({"camera": False}, "[camera]"),
        ({"mesh": "crease_angle = 30.0"}, "mesh.path"),
        ({"camera": "target = [0.0, 0.0, 0.0]\nwidth = 8\nheight = 8"}, "camera.eye"),
        ({"camera": "eye = [0.0, 0.0, 3.0]\nwidth = 8\nheight = 8"}, "camera.target"),
        ({"camera": "eye = [0.0, 0.0, 3.0]\ntarget = [0.0, 0.0, 0.0]\nheight = 8"}, "camera.width"),
        ({"camera": "eye = [0.0, 0.0, 3.0]\ntarget = [0.0, 0.0, 0.0]\nwidth = 8"}, "camera.height"),
        ({"light": "intensity = 1.0"}, "lights[0].position"),
        ({"light": False}, "[[lights]]"),
        ({"extra": "[material]\nrd = 0.5"}, "material.ra"),
    ],
)
def test_missing_required(tmp_path, kwargs, key):
    message = load_error(write_scene(tmp_path, **kwargs))
    assert "missing" in message or "required" in message, message
    assert key in message


@pytest.mark.parametrize(
    "kwargs, key, valid",
    [
        ({"top": "ambiant = 0.1"}, "ambiant", "ambient"),
        ({"mesh": MINIMAL["mesh"] + "\ncrease = 30.0"}, "mesh.crease", "crease_angle"),
        ({"camera": MINIMAL["camera"] + "\nfov = 40.0"}, "camera.fov", "fov_y"),
        ({"extra": "[[lights]]\nposition = [0.0, 1.0, 1.0]\ncolour = 1.0"}, "lights[1].colour", "intensity"),
        ({"extra": "[material]\nra = 0.1\nrd = 0.5\nshininess = 3.0"}, "material.shininess", "h"),
        ({"extra": "[render]\nshade = 'flat'"}, "render.shade", "two_sided"),
    ],
)
def test_unknown_keys_list_the_valid_ones(tmp_path, kwargs, key, valid):
    message = load_error(write_scene(tmp_path, **kwargs))
    assert f"unknown key {key}" in message and "valid:" in message and valid in message


CAM = "eye = [0.0, 0.0, 3.0]\ntarget = [0.0, 0.0, 0.0]\n"


@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"camera": CAM + 'width = "big"\nheight = 8'}, "camera.width"),
        ({"camera": CAM + "width = 8.0\nheight = 8"}, "camera.width"),
        ({"camera": CAM + "width = 8\nheight = true"}, "camera.height"),
        ({"camera": "eye = [1, 2]\ntarget = [0.0, 0.0, 0.0]\nwidth = 8\nheight = 8"}, "camera.eye"),
        ({"camera": CAM + "width = 8\nheight = 8\nfov_y = true"}, "camera.fov_y"),
        ({"camera": CAM + "width = 8\nheight = 8\nup = [0, true, 0]"}, "camera.up"),
        ({"mesh": "path = 3"}, "mesh.path"),
        ({"mesh": MINIMAL["mesh"] + "\nnormalize = 1"}, "mesh.normalize"),
        ({"light": "position = [1.0, 2.0, 3.0]\nintensity = [1.0, 0.5]"}, "lights[0].intensity"),
        ({"top": "ambient = 'dim'"}, "ambient"),
        ({"extra": "[material]\nra = 0.1\nrd = 0.5\nh = [1.0, 2.0, 3.0]"}, "material.h"),
        ({"extra": "[render]\ntwo_sided = 'yes'"}, "render.two_sided"),
        ({"extra": "[render]\nshading = 1"}, "render.shading"),
        ({"top": "render = 1"}, "render"),
        ({"extra": "[lights]\nposition = [1.0, 2.0, 3.0]", "light": False}, "lights"),
    ],
)
def test_wrong_types(tmp_path, kwargs, key):
    message = load_error(write_scene(tmp_path, **kwargs))
    assert f"{key} must be" in message, message


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"extra": "[render]\nshading = 'toon'"}, ["render", "shading", "'toon'", "'gouraud'"]),
        ({"extra": "[render]\nspecular = 'cook'"}, ["specular", "'blinn'"]),
        ({"camera": MINIMAL["camera"] + '\nprojection = "fisheye"'}, ["projection", "'orthographic'"]),
        ({"camera": CAM + "width = 0\nheight = 8"}, ["[camera]", "width"]),
        ({"camera": CAM.replace("3.0", "0.0") + "width = 8\nheight = 8"}, ["[camera]", "eye == target"]),
        ({"camera": MINIMAL["camera"] + "\nfov_y = 200.0"}, ["[camera]", "fov_y"]),
        ({"light": "position = [1.0, 2.0, 3.0]\nintensity = -1.0"}, ["[lights]", "non-negative"]),
        ({"top": "ambient = -0.5"}, ["ambient"]),
        ({"extra": "[material]\nra = 0.1\nrd = 0.5\nh = 0.5"}, ["[material]", "h must be"]),
        ({"mesh": 'path = "missing.obj"'}, ["[mesh]", "missing.obj", "no such file"]),
        ({"mesh": MINIMAL["mesh"] + "\ncrease_angle = 500.0"}, ["[mesh]", "crease_angle"]),
    ],
)
def test_invalid_values(tmp_path, kwargs, words):
    message = load_error(write_scene(tmp_path, **kwargs))
    for word in words:
        assert word in message, (word, message)
