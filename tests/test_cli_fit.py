import json
import pathlib

import numpy as np
import pytest

import diffphong as dp
from diffphong._cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]

SCENE = """ambient = 0.15
[mesh]
path = "{mesh}"
[camera]
eye = [0.5, 0.8, 3.0]
target = [0.0, 0.0, 0.0]
fov_y = 45.0
width = 48
height = 40
[[lights]]
position = [2.0, 2.5, 3.0]
intensity = [1.0, 0.9, 0.8]
[material]
ra = 0.2
rd = 0.6
rs = 0.5
h = 25.0
[render]
shading = "gouraud"
"""


@pytest.fixture
def scene_file(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(SCENE.format(mesh=(ROOT / "data" / "meshes" / "sphere.obj").as_posix()))
    return path


def test_fit_end_to_end(tmp_path, scene_file, capsys):
    assert main(["render", str(scene_file), "-o", str(tmp_path / "target.exr")]) == 0
    out_json, fitted = tmp_path / "fit.json", tmp_path / "fitted.exr"
    code = main(["fit", str(tmp_path / "target.exr"), "--scene", str(scene_file), "--json", str(out_json),
                 "--render", str(fitted), "--solver", "dogleg"])
    text = capsys.readouterr().out
    assert code == 0, text
    result = json.loads(out_json.read_text())
    assert result["success"] and result["options"]["shading"] == "gouraud"  # from the scene's [render]
    for name, value in dict(ra=0.2, rd=0.6, rs=0.5, h=25.0).items():
        assert result["params"][name] == pytest.approx(value, rel=1e-5)  # the EXR target is float32
    assert "+/-" in text and "rd" in text
    np.testing.assert_allclose(dp.read_image(fitted), dp.read_image(tmp_path / "target.exr"), atol=1e-5)


def test_fit_refuses_to_overwrite_and_reports_bad_input(tmp_path, scene_file, capsys):
    target = tmp_path / "target.exr"
    assert main(["render", str(scene_file), "-o", str(target)]) == 0
    capsys.readouterr()
    assert main(["fit", str(target), "--scene", str(scene_file), "--json", str(target)]) == 2
    assert "refusing to overwrite input" in capsys.readouterr().err
    small = tmp_path / "small.exr"
    dp.write_image(small, np.ones((8, 8, 3), np.float32))
    assert main(["fit", str(small), "--scene", str(scene_file)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "8x8" in err[0]
    assert main(["fit", str(target), "--scene", str(scene_file), "--model", "shiny"]) == 2


def test_demo_recovers_the_bundled_material(capsys):
    assert main(["demo", "--noise", "0"]) == 0
    out = capsys.readouterr().out
    assert "success" in out and "rd_r" in out
    errors = [float(line.split()[-1]) for line in out.splitlines() if line.strip().split()[:1] and line.split()[0] in
              ("ra_r", "ra_g", "ra_b", "rd_r", "rd_g", "rd_b", "rs_r", "rs_g", "rs_b", "h")]
    assert len(errors) == 10 and max(errors) < 1e-6


def test_a_fit_that_is_not_a_success_exits_1_and_writes_the_json_only(tmp_path, scene_file, capsys):
    target = tmp_path / "target.exr"
    assert main(["render", str(scene_file), "-o", str(target)]) == 0
    out_json, fitted = tmp_path / "fit.json", tmp_path / "fitted.exr"
    argv = ["fit", str(target), "--scene", str(scene_file), "--json", str(out_json), "--render", str(fitted),
            "--max-steps", "1"]
    assert main(argv) == 1
    result = json.loads(out_json.read_text())
    assert result["success"] is False and result["message"]
    assert not fitted.exists() and "--force-output" in capsys.readouterr().out
    assert main(argv + ["--force", "--force-output"]) == 1
    assert fitted.exists()


def test_a_closed_stdout_costs_no_output_and_exits_quietly(tmp_path, scene_file):
    """`diffphong fit ... --json o.json | head -0`: the reader is gone before the summary is
    printed. The JSON is written first; the broken pipe exits with 141 (128 + SIGPIPE, as the
    shell reports other tools) and prints no error (it once exited 2 as "bad input", JSON unwritten)."""
    import os
    import subprocess
    import sys

    target = tmp_path / "target.exr"
    assert main(["render", str(scene_file), "-o", str(target)]) == 0
    out_json = tmp_path / "o.json"
    env = dict(os.environ, DIFFPHONG_CACHE_DIR=str(tmp_path / "cache"))
    child = subprocess.Popen([sys.executable, "-m", "diffphong", "fit", str(target), "--scene", str(scene_file),
                              "--model", "gray", "--json", str(out_json), "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    child.stdout.close()  # as `head` does once it has what it wants
    err = child.stderr.read().decode()
    assert child.wait(timeout=300) == 141, err
    assert "error" not in err and "Traceback" not in err, err
    assert json.loads(out_json.read_text())["success"] is True


def test_hints_use_the_command_lines_flags():
    from fitting._cli_fit import _as_flags

    text = "try model='auto' (coloured); shading='auto'; specular='auto'; start closer (init=) or use several starts (starts=)"
    assert _as_flags(text) == ("try --model auto (coloured); --shading auto; --specular auto; start closer (--init)"
                               " or use several starts (--starts)")
