"""Nothing lost: a killed writer leaves the old file or the new one, and the CLI never overwrites an
input, nor an existing output without `--force`.

(The basic refusals — `render -o` over an existing file, over the scene or the mesh, `fit --json`
over the target — are in test_cli.py and test_cli_fit.py; atomic_write's own behaviour on an
exception is in test_image_io.py.)
"""

import json
import os
import pathlib
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import diffphong as dp
from diffphong._cli import main

from corpus.make_corpus import good_mesh_text, good_scene_text

ROOT = pathlib.Path(__file__).resolve().parents[1]

# The writer loads only _atomic and _image_io: a bare `diffphong` package object stands in for
# __init__, which would import JAX (2 s per process).
WRITER = """
import json, sys, types
import numpy as np
package = types.ModuleType("diffphong")
package.__path__ = [sys.argv[1] + "/diffphong"]
sys.modules["diffphong"] = package
from diffphong._atomic import write_text_atomic
from diffphong._image_io import write_image

kind, path = sys.argv[2], sys.argv[3]
def content(version):
    rng = np.random.default_rng(version)
    if kind == "exr":
        return rng.random((512, 512, 3), dtype=np.float32)
    return json.dumps({"version": version, "values": rng.random(200_000).tolist()})
versions = [content(0), content(1)]
write = write_image if kind == "exr" else write_text_atomic
write(path, versions[0])
print("ready", flush=True)
i = 1
while True:
    write(path, versions[i % 2])
    i += 1
"""


def _expected(kind: str, version: int):
    rng = np.random.default_rng(version)
    if kind == "exr":
        return rng.random((512, 512, 3), dtype=np.float32)
    return {"version": version, "values": rng.random(200_000).tolist()}


def test_a_killed_writer_leaves_the_old_file_or_the_new_one(tmp_path):
    runs = [("exr", d) for d in (0.02, 0.1, 0.25, 0.45)] + [("json", d) for d in (0.05, 0.2)]
    procs = []
    for i, (kind, delay) in enumerate(runs):
        folder = tmp_path / f"run{i}"
        folder.mkdir()
        path = folder / f"out.{kind}"
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(ROOT), kind, str(path)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append((proc, kind, delay, path))
    try:
        for proc, kind, delay, path in procs:
            ready, _, _ = select.select([proc.stdout], [], [], 60)
            line = proc.stdout.readline() if ready else ""
            if line.strip() != "ready":
                proc.kill()
                pytest.fail(f"the writer did not start: {proc.stderr.read()[-2000:]}")
        start = time.monotonic()
        for proc, kind, delay, path in sorted(procs, key=lambda p: p[2]):
            time.sleep(max(0.0, start + delay - time.monotonic()))
            proc.send_signal(signal.SIGKILL)
    finally:
        for proc, *_ in procs:
            proc.kill()
            proc.wait(timeout=30)
            proc.stdout.close()
            proc.stderr.close()

    expected = {kind: [_expected(kind, 0), _expected(kind, 1)] for kind in ("exr", "json")}
    torn_writes = 0
    for proc, kind, delay, path in procs:
        assert proc.returncode == -signal.SIGKILL
        if kind == "exr":
            image = dp.read_image(path)
            assert any(np.array_equal(image, e) for e in expected["exr"]), (path, delay)
        else:
            assert json.loads(path.read_text()) in expected["json"], (path, delay)
        # SIGKILL leaves no chance to clean up: at most the one hidden temporary it was writing.
        others = sorted(p.name for p in path.parent.iterdir() if p != path)
        assert len(others) <= 1 and all(n.startswith(f".{path.stem}.tmp-") for n in others), others
        torn_writes += bool(others) and (path.parent / others[0]).stat().st_size > 0
    assert torn_writes >= 1, "no kill landed in the middle of a write: the test proved nothing"


# ---- the command line ----

@pytest.fixture
def job(tmp_path):
    """A folder with a small scene, its mesh, a rendered target and a mask."""
    (tmp_path / "ball.obj").write_text(good_mesh_text())
    scene = tmp_path / "scene.toml"
    scene.write_text(good_scene_text(mesh="ball.obj"))
    loaded = dp.load_scene(scene)
    image = np.asarray(dp.render(loaded.scene, loaded.material))
    dp.write_image(tmp_path / "target.exr", image)
    dp.write_image(tmp_path / "mask.png", np.ones(image.shape[:2]))
    return tmp_path


def _fit_args(job, *extra):
    return ["fit", str(job / "target.exr"), "--scene", str(job / "scene.toml"), "--mask", str(job / "mask.png"), *extra]


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


@pytest.mark.parametrize("flag", ["--json", "--render"])
@pytest.mark.parametrize("victim", ["target.exr", "scene.toml", "mask.png", "ball.obj"])
def test_fit_never_overwrites_an_input_even_with_force(job, capsys, flag, victim):
    before = _snapshot(job)
    assert main(_fit_args(job, flag, str(job / victim), "--force")) == 2
    assert "refusing to overwrite input" in capsys.readouterr().err
    assert _snapshot(job) == before


def test_inputs_are_found_through_links_and_dot_dots(job, capsys):
    (job / "link.exr").symlink_to(job / "target.exr")
    (job / "sub").mkdir()
    before = _snapshot(job)
    for out in (job / "link.exr", job / "sub" / ".." / "target.exr"):
        assert main(_fit_args(job, "--render", str(out), "--force")) == 2
        assert "refusing to overwrite input" in capsys.readouterr().err
    assert main(["render", str(job / "scene.toml"), "-o", str(job / "sub" / ".." / "ball.obj"), "--force"]) == 2
    assert "refusing to overwrite input" in capsys.readouterr().err
    assert _snapshot(job) == before


def test_a_hard_link_to_an_input_is_replaced_not_written_through(job, capsys):
    os.link(job / "target.exr", job / "alias.exr")
    target = (job / "target.exr").read_bytes()
    assert main(_fit_args(job, "--render", str(job / "alias.exr"), "--force")) == 0
    capsys.readouterr()
    assert (job / "target.exr").read_bytes() == target
    assert (job / "alias.exr").stat().st_ino != (job / "target.exr").stat().st_ino


def test_fit_with_several_targets_checks_each_numbered_output(job, capsys):
    # --render fitted.exr writes fitted-0.exr and fitted-1.exr: here those are the targets.
    for i in range(2):
        (job / f"fitted-{i}.exr").write_bytes((job / "target.exr").read_bytes())
    before = _snapshot(job)
    args = ["fit", str(job / "fitted-0.exr"), str(job / "fitted-1.exr"), "--scene", str(job / "scene.toml"),
            "--render", str(job / "fitted.exr"), "--force"]
    assert main(args) == 2
    assert "refusing to overwrite input" in capsys.readouterr().err
    assert _snapshot(job) == before


@pytest.mark.parametrize("flag, name", [("--json", "fit.json"), ("--render", "fitted.exr")])
def test_fit_refuses_an_existing_output_unless_forced(job, capsys, flag, name):
    out = job / name
    out.write_bytes(b"precious")
    assert main(_fit_args(job, flag, str(out))) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    assert out.read_bytes() == b"precious"
    assert main(_fit_args(job, flag, str(out), "--force")) == 0
    capsys.readouterr()
    if flag == "--json":
        assert json.loads(out.read_text())["success"]
    else:
        np.testing.assert_allclose(dp.read_image(out), dp.read_image(job / "target.exr"), atol=1e-5)


def test_a_failed_run_leaves_forced_outputs_untouched(job, capsys):
    (job / "bad.exr").write_bytes(b"not an image")
    (job / "broken.toml").write_text(good_scene_text(mesh="nowhere.obj"))
    for name in ("fit.json", "fitted.exr", "render.exr"):
        (job / name).write_bytes(b"precious")
    before = _snapshot(job)
    args = ["fit", str(job / "bad.exr"), "--scene", str(job / "scene.toml"), "--json", str(job / "fit.json"),
            "--render", str(job / "fitted.exr"), "--force"]
    assert main(args) == 2
    assert "bad.exr" in capsys.readouterr().err
    assert main(["render", str(job / "broken.toml"), "-o", str(job / "render.exr"), "--force"]) == 2
    assert "nowhere.obj" in capsys.readouterr().err
    assert _snapshot(job) == before


def test_fit_refuses_json_and_render_to_the_same_file(job, capsys):
    out = job / "out.exr"
    code = main(_fit_args(job, "--json", str(out), "--render", str(out)))
    capsys.readouterr()
    assert code == 2 and not out.exists()
