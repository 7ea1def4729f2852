"""The benchmark: a seconds-long smoke run of `python -m benchmarks`, its peers' models, and the OpenGL check."""

import csv
import math

import numpy as np
import pytest

from benchmarks.render import CHECK_TOLERANCE, interior


def test_smoke_run_writes_finite_numbers(tmp_path):
    from benchmarks.__main__ import main

    assert main(["all", "--smoke", "--out", str(tmp_path)]) == 0
    with open(tmp_path / "benchmarks.csv") as f:
        rows = list(csv.DictReader(f))
    benches = {r["bench"] for r in rows}
    assert {"render", "fit", "fit-size", "fit-matrix", "eval", "bandwidth"} <= benches
    timed = [float(r["median_s"]) for r in rows if r.get("median_s")]
    assert timed and all(math.isfinite(t) and t > 0 for t in timed)
    errors = [float(r["error"]) for r in rows if r["bench"] == "fit-matrix"]
    assert errors and max(errors) < 1e-8  # the default fit recovers a noise-free float64 target
    summary = (tmp_path / "benchmarks.md").read_text()
    for heading in ("## Machine", "## Goals", "## Render", "## Fit", "## The limit"):
        assert heading in summary
    pytest.importorskip("matplotlib")
    for chart in ("render-triangles.png", "render-pixels.png", "fit-front.png", "fit-sizes.png"):
        assert 0 < (tmp_path / chart).stat().st_size < 200_000


def test_interior_pixels():
    face_id = -np.ones((6, 7), np.int32)
    face_id[1:5, 1:6] = 3
    face_id[1:5, 5] = 4
    inner = interior(face_id)
    assert inner.sum() == 2 * 2 and inner[2:4, 2:4].all()


@pytest.mark.parametrize("model, shading", [("gray", "phong"), ("rgb", "gouraud")])
def test_numpy_peer_is_the_same_image_model(model, shading):
    from benchmarks.fit import Problem, numpy_model

    p = Problem("sphere", 48, model, shading, "float64")
    residual, x0, lower = numpy_model(p)
    assert np.max(np.abs(residual(np.asarray(list(p.truth.values()))))) < 1e-12
    assert np.max(np.abs(residual(x0))) > 1e-2


def _gl():
    from benchmarks.gl import GLRenderer, GLUnavailable

    try:
        return GLRenderer()
    except GLUnavailable as e:
        pytest.skip(f"OpenGL unavailable: {e}")


@pytest.mark.parametrize("shading, specular", [("gouraud", "blinn"), ("phong", "phong")])
def test_opengl_agrees_on_interior_pixels(shading, specular):
    import trimesh

    import diffphong as dp
    from benchmarks.render import MATERIAL, scene_at

    gl = _gl()
    tm = trimesh.creation.icosphere(subdivisions=3)
    scene = scene_at(dp.Mesh(tm.vertices, tm.faces), 96, np.float64)
    material = dp.Material(*MATERIAL)
    ours = np.asarray(dp.render(scene, material, shading=shading, specular=specular))
    theirs = gl.render(scene, material, shading)
    face_id = np.asarray(dp.rasterize(scene).face_id)
    inner = interior(face_id)
    assert inner.sum() > 500
    assert np.abs(ours - theirs)[inner].max() <= CHECK_TOLERANCE
    assert np.mean((theirs.max(axis=-1) > 0) == (face_id >= 0)) > 0.999


def test_results_are_not_replaced_without_force(tmp_path):
    from benchmarks.__main__ import main

    (tmp_path / "benchmarks.md").write_text("someone's results")
    with pytest.raises(SystemExit, match="--force"):
        main(["render", "--smoke", "--out", str(tmp_path)])
    (tmp_path / "stability.csv").write_text("someone's study")
    with pytest.raises(SystemExit, match="stability.csv"):
        main(["stability", "--quick", "--out", str(tmp_path)])
    assert (tmp_path / "benchmarks.md").read_text() == "someone's results"
    assert (tmp_path / "stability.csv").read_text() == "someone's study"
