import pathlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import diffphong as dp
from diffphong import _cli
from diffphong._cli import main
from diffphong._scene_file import load_scene

DATA = pathlib.Path(__file__).resolve().parents[1] / "data"
DEFAULT = dp.DEFAULT_SCENE
SPHERE = DATA / "meshes" / "sphere.obj"


def one_error_line(capsys) -> str:
    out, err = capsys.readouterr()
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("diffphong: error: "), err
    assert "Traceback" not in err and out == ""
    return lines[0]


def small_scene(tmp_path, material=True) -> pathlib.Path:
    text = DEFAULT.read_text().replace('path = "sphere.obj"', f'path = "{SPHERE.as_posix()}"')
    text = text.replace("width = 256", "width = 24").replace("height = 256", "height = 16")
    if not material:
        text = text.split("[material]")[0]
    path = tmp_path / "small.toml"
    path.write_text(text)
    return path


def test_render_default_exr_matches_render(tmp_path, capsys):
    out = tmp_path / "sphere.exr"
    assert main(["render", str(DEFAULT), "-o", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    assert "\n" not in line and str(out) in line and "256x256" in line and line.endswith(" s")
    loaded = load_scene(DEFAULT)
    expected = np.asarray(dp.render(loaded.scene, loaded.material, loaded.options))
    image = dp.read_image(out)
    assert image.shape == (256, 256, 3)
    np.testing.assert_allclose(image, expected, rtol=0, atol=1e-6)
    assert expected.max() > 0.5  # not a black image

    png = tmp_path / "sphere.png"
    assert main(["render", str(DEFAULT), "-o", str(png)]) == 0
    np.testing.assert_allclose(dp.read_image(png), np.clip(expected, 0, 1), atol=0.01)


def test_size_and_options_override_the_file(tmp_path, capsys):
    out = tmp_path / "small.exr"
    args = ["--width", "20", "--height", "12", "--shading", "flat", "--specular", "blinn",
            "--two-sided", "--material", "0.1,0.5,0.3,10"]
    assert main(["render", str(DEFAULT), "-o", str(out), *args]) == 0
    assert "20x12" in capsys.readouterr().out
    loaded = load_scene(DEFAULT)
    c = loaded.scene.camera
    camera = dp.Camera(c.eye, c.target, c.up, c.fov_y, 20, 12, c.projection, c.ortho_height, c.near)
    scene = dp.Scene(loaded.scene.mesh, camera, loaded.scene.lights, loaded.scene.ambient)
    material = dp.Material(0.1, 0.5, 0.3, 10.0)
    expected = dp.render(scene, material, "flat", "blinn", "perspective", True)
    np.testing.assert_allclose(dp.read_image(out), expected, rtol=0, atol=1e-6)


def test_only_width_given_keeps_the_file_height(tmp_path):
    out = tmp_path / "wide.exr"
    assert main(["render", str(small_scene(tmp_path)), "-o", str(out), "--width", "32"]) == 0
    assert dp.read_image(out).shape == (16, 32, 3)


def test_refuses_to_overwrite_without_force(tmp_path, capsys):
    scene = small_scene(tmp_path)
    out = tmp_path / "out.exr"
    out.write_bytes(b"precious")
    assert main(["render", str(scene), "-o", str(out)]) == 2
    assert "exists" in one_error_line(capsys) and out.read_bytes() == b"precious"
    assert main(["render", str(scene), "-o", str(out), "--force"]) == 0
    assert dp.read_image(out).shape == (16, 24, 3)


@pytest.mark.parametrize("target", ["scene", "mesh"])
def test_never_overwrites_an_input(tmp_path, capsys, target):
    scene = small_scene(tmp_path)
    mesh = tmp_path / "ball.obj"
    mesh.write_bytes(SPHERE.read_bytes())
    scene.write_text(scene.read_text().replace(SPHERE.as_posix(), "ball.obj"))
    victim = scene if target == "scene" else mesh
    before = victim.read_bytes()
    assert main(["render", str(scene), "-o", str(victim), "--force"]) == 2
    assert "refusing to overwrite input" in one_error_line(capsys)
    assert victim.read_bytes() == before


def test_bad_scene_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(small_scene(tmp_path).read_text().replace("width = 24", 'width = "big"'))
    assert main(["render", str(bad), "-o", str(tmp_path / "x.exr")]) == 2
    line = one_error_line(capsys)
    assert str(bad) in line and "camera.width" in line
    assert not (tmp_path / "x.exr").exists()
    with pytest.raises(dp.SceneFileError):
        main(["--debug", "render", str(bad), "-o", str(tmp_path / "x.exr")])
    with pytest.raises(dp.SceneFileError):
        main(["render", str(bad), "-o", str(tmp_path / "x.exr"), "--debug"])


def test_material_from_flag_else_file_else_error(tmp_path, capsys):
    scene = small_scene(tmp_path, material=False)
    assert main(["render", str(scene), "-o", str(tmp_path / "a.exr")]) == 2
    assert "--material" in one_error_line(capsys)
    assert main(["render", str(scene), "-o", str(tmp_path / "a.exr"), "--material", "0.2,0.6,0.5,0.5"]) == 2
    assert "--material" in one_error_line(capsys)  # h < 1
    assert main(["render", str(scene), "-o", str(tmp_path / "a.exr"), "--material", "0.2,0.6,0.5,30"]) == 0


@pytest.mark.parametrize(
    "args",
    [["--material", "0.1,0.2"], ["--shading", "toon"], ["--width", "wide"], []],
)
def test_usage_errors_exit_2(tmp_path, capsys, args):
    argv = ["render", str(DEFAULT), *args] + (["-o", str(tmp_path / "x.exr")] if args else [])
    assert main(argv) == 2
    assert "usage:" in capsys.readouterr().err


def test_unsupported_output_format(tmp_path, capsys):
    assert main(["render", str(small_scene(tmp_path)), "-o", str(tmp_path / "x.bmp")]) == 2
    assert "unsupported image format" in one_error_line(capsys)


def _poke_module(monkeypatch, tmp_path, source: str) -> _cli.Subcommand:
    (tmp_path / "poke_command.py").write_text(textwrap.dedent(source))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "poke_command", raising=False)
    return _cli.Subcommand("poke", "test command", "poke_command")


def test_a_table_command_gets_the_error_policy(monkeypatch, tmp_path, capsys):
    poke = _poke_module(monkeypatch, tmp_path, """
        import diffphong as dp

        def arguments(parser):
            parser.add_argument("thing")

        def run(args):
            raise dp.MeshError(f"bad {args.thing}")
    """)
    commands = _cli.COMMANDS + (poke,)
    assert main(["poke", "mesh"], commands) == 2
    assert one_error_line(capsys) == "diffphong: error: bad mesh"
    assert main(["--help"], commands) == 0 and "poke" in capsys.readouterr().out


def test_a_command_whose_module_fails_to_import_says_why(monkeypatch, tmp_path, capsys):
    poke = _poke_module(monkeypatch, tmp_path, """
        import a_package_that_is_not_installed_zz
    """)
    commands = _cli.COMMANDS + (poke,)
    assert main(["poke", "x"], commands) == 2
    line = one_error_line(capsys)
    assert "'poke' command could not be loaded" in line and "a_package_that_is_not_installed_zz" in line
    # The other commands are unaffected, and --debug shows the real traceback.
    assert main(["--help"], commands) == 0 and "poke" in capsys.readouterr().out
    with pytest.raises(_cli.CommandLoadError) as info:
        main(["--debug", "poke", "x"], commands)
    assert isinstance(info.value.__cause__, ModuleNotFoundError)


def test_render_does_not_load_the_fitter():
    code = "import sys; from diffphong._cli import build_parser; build_parser(['render']); print('fitting' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout.strip() == "False"


def test_python_m_version():
    command = [sys.executable, "-m", "diffphong", "--version"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 0 and result.stdout.strip() == f"diffphong {dp.__version__}"
