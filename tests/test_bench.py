"""The benchmark: a seconds-long smoke run of `python -m benchmarks`, its peers' models, and the OpenGL check."""

import csv
import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from benchmarks.render import CHECK_TOLERANCE, interior


ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_smoke_run_writes_finite_numbers(tmp_path):
    # In a child process: Mesa's llvmpipe and XLA each bring their own LLVM, and after the OpenGL
    # peer has run, a later XLA compilation in the same process can crash.
    run = subprocess.run([sys.executable, "-m", "benchmarks", "all", "--smoke", "--out", str(tmp_path)], cwd=ROOT,
                         capture_output=True, text=True, timeout=900, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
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


_GL_CHILD = """
import sys, numpy as np, trimesh, jax
jax.config.update("jax_enable_x64", True)
import diffphong as dp
from benchmarks.gl import GLRenderer, GLUnavailable
from benchmarks.render import ATTENUATION, MATERIAL, scene_at
try:
    gl = GLRenderer()
except GLUnavailable as e:
    print(f"unavailable: {e}")
    sys.exit(0)
tm = trimesh.creation.icosphere(subdivisions=3)
for falloff in ((1.0, 0.0, 0.0), ATTENUATION):
    scene = scene_at(dp.Mesh(tm.vertices, tm.faces), 96, np.float64, falloff)
    for shading in ("gouraud", "phong"):
        np.save(f"{sys.argv[1]}/{shading}{falloff}.npy", gl.render(scene, dp.Material(*MATERIAL), shading))
from benchmarks.albedo import opengl_sphere
np.save(f"{sys.argv[1]}/textured.npy", gl.render(*opengl_sphere(), "gouraud"))
"""


@pytest.fixture(scope="module")
def opengl_images(tmp_path_factory):
    """OpenGL's images of the test scene, rendered in a child process (see the smoke run's comment)."""
    folder = tmp_path_factory.mktemp("gl")
    run = subprocess.run([sys.executable, "-c", _GL_CHILD, str(folder)], cwd=ROOT, capture_output=True, text=True,
                         timeout=600, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
    if run.stdout.startswith("unavailable"):
        pytest.skip(f"OpenGL {run.stdout.strip()}")
    from benchmarks.render import ATTENUATION

    images = {(shading, falloff): np.load(folder / f"{shading}{falloff}.npy")
              for shading in ("gouraud", "phong") for falloff in ((1.0, 0.0, 0.0), ATTENUATION)}
    return {**images, "textured": np.load(folder / "textured.npy")}


@pytest.mark.parametrize("falloff", [(1.0, 0.0, 0.0), "ATTENUATION"])
@pytest.mark.parametrize("shading, specular", [("gouraud", "blinn"), ("phong", "phong")])
def test_opengl_agrees_on_interior_pixels(shading, specular, falloff, opengl_images):
    """Our render against OpenGL's, without falloff and with `GL_CONSTANT/LINEAR/QUADRATIC_ATTENUATION`
    = `benchmarks.render.ATTENUATION` (the falloff then dims the image by 3.5-5x: a check that it is there)."""
    import trimesh

    import diffphong as dp
    from benchmarks.render import ATTENUATION, MATERIAL, scene_at

    falloff = ATTENUATION if falloff == "ATTENUATION" else falloff
    tm = trimesh.creation.icosphere(subdivisions=3)
    scene = scene_at(dp.Mesh(tm.vertices, tm.faces), 96, np.float64, falloff)
    material = dp.Material(*MATERIAL)
    ours = np.asarray(dp.render(scene, material, shading=shading, specular=specular))
    theirs = opengl_images[shading, falloff]
    face_id = np.asarray(dp.rasterize(scene).face_id)
    inner = interior(face_id)
    assert inner.sum() > 500
    assert np.abs(ours - theirs)[inner].max() <= CHECK_TOLERANCE
    assert np.mean((theirs.max(axis=-1) > 0) == (face_id >= 0)) > 0.999


@pytest.mark.parametrize("shading, specular", [("gouraud", "blinn"), ("phong", "phong")])
def test_opengl_targets_are_explained_as_float32_and_as_float64(shading, specular, opengl_images):
    """The peer's float32 render, fitted with the float64 scene at the right shading and
    specular form: a success whether the array is float32 or the same values as float64 (the
    verdict once failed the latter, structure 6.8e3 on the cow: a float32 lattice in a float64
    array is now read as float32 precision), the material recovered."""
    import trimesh

    import diffphong as dp
    import fitting
    from benchmarks.render import MATERIAL, scene_at

    tm = trimesh.creation.icosphere(subdivisions=3)
    scene = scene_at(dp.Mesh(tm.vertices, tm.faces), 96, np.float64)
    theirs = np.asarray(opengl_images[shading, (1.0, 0.0, 0.0)], np.float32)
    ra, rd, rs, h = MATERIAL
    for target in (theirs, theirs.astype(np.float64)):
        r = fitting.fit(target, scene, model="rgb", shading=shading, specular=specular)
        assert r.success and r.explained, (target.dtype, r.message)
        assert r.structure < 0.05, r.structure  # measured 0.015 (Gouraud), 6.5e-4 (Phong), either dtype
        assert r.params["h"] == pytest.approx(h, rel=1e-3) and r.params["rd_g"] == pytest.approx(rd[1], rel=1e-3)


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


def test_stability_charts_are_redrawn_from_the_csv_alone(tmp_path):
    """`python -m benchmarks stability --charts`: a basin panel's cells land where their starts are
    (rows h, columns rs, ascending), from a hand-written stability.csv; the four charts are drawn."""
    from benchmarks import stability
    from benchmarks.__main__ import main

    rows = [dict(study="basin", mesh="sphere", grid="rs x h", solver="lm", x=x, y=y, status=status)
            for (x, y, status) in [(0.1, 1.0, "converged"), (1.0, 1.0, "failed"),
                                   (0.1, 10.0, "wrong minimum"), (1.0, 10.0, "converged")]]
    rows += [dict(study="noise", noise=n, median_error=e, coverage=c) for n, e, c in [(0.01, 0.02, 0.9), (0.1, 0.2, 0.95)]]
    rows += [dict(study="gouraud", faces=f, shading=s, h_error=0.0) for f in (20, 80) for s in ("gouraud", "phong")]
    rows += [dict(study="precision", h=h, dtype=d, error=1e-9) for h in (1.0, 10.0) for d in ("float64", "float32")]
    keys = sorted({k for r in rows for k in r})
    with open(tmp_path / "stability.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    charts = stability.charts_from_csv(tmp_path / "stability.csv")
    ((title, xs, ys, status),) = charts["basin"]
    assert title == "sphere rs x h lm" and list(xs) == [0.1, 1.0] and list(ys) == [1.0, 10.0]
    assert status.tolist() == [[0, 2], [1, 0]]
    assert charts["noise"] == ([0.01, 0.1], [0.02, 0.2], [0.9, 0.95])
    assert charts["gouraud"] == ([20, 80], {"gouraud": [1e-16, 1e-16], "phong": [1e-16, 1e-16]})
    (tmp_path / "stability-basin.png").write_text("someone's chart")
    with pytest.raises(SystemExit, match="--force"):  # charts are results too
        main(["stability", "--charts", "--out", str(tmp_path)])
    assert main(["stability", "--charts", "--force", "--out", str(tmp_path)]) == 0
    assert all((tmp_path / name).stat().st_size > 1000 for name in stability.CHARTS)
    (tmp_path / "stability.csv").unlink()
    with pytest.raises(SystemExit, match="stability.csv, which does not exist"):
        main(["stability", "--charts", "--force", "--out", str(tmp_path)])


def test_an_opengl_textured_target_is_recovered(opengl_images):
    """OpenGL's fixed-function texturing (Gouraud, GL_MODULATE, separate specular colour, GL_LINEAR) of a sphere
    against ours, then fitted back with `fit(albedo=...)`. Measured: pixels agree to 2.1e-7 (median) and
    1.7e-4 (largest); rs and h to 1.5e-4 and 2.2e-4; the 46 interior texels to 9.8e-4 at most, 98.6% within 3
    standard errors."""
    import diffphong as dp
    import fitting
    from benchmarks.albedo import opengl_scores, opengl_sphere

    scene, material = opengl_sphere()
    theirs = opengl_images["textured"]
    ours = np.asarray(dp.render(scene, material, shading="gouraud", specular="blinn"))
    covered = np.asarray(dp.rasterize(scene).mask)
    diff = np.abs(theirs - ours).max(-1)[covered]
    assert np.median(diff) <= 1e-6 and diff.max() <= 5e-4, (np.median(diff), diff.max())
    albedo = material.rd
    result = fitting.fit(theirs.astype(np.float64), scene, shading="gouraud", specular="blinn",
                         albedo=albedo.with_values(np.full((albedo.size, 3), 0.5)))
    assert result.success, result.message
    assert abs(result.params["rs_g"] - 0.5) <= 5e-4 * 0.5 and abs(result.params["h"] - 20) <= 5e-4 * 20
    scores = opengl_scores(result, albedo, scene)
    assert scores["interior"] >= 40 and scores["max"] <= 2e-3 and scores["within_3se"] >= 0.95, scores


def test_first_fit_benchmark_times_a_fresh_process(capsys):
    """`python -m benchmarks.first_fit` (the README's first-fit figure): one fresh process at 48²
    prints its row, a positive wall time, the programs it compiled and the ladder's choice."""
    import fitting
    from benchmarks import first_fit

    assert first_fit.main(["--runs", "1", "--sizes", "48"]) == 0
    row = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 48²")]
    assert len(row) == 1, row
    cells = [c.strip() for c in row[0].strip("|").split("|")]
    assert float(cells[1]) > 0 and int(cells[3]) >= 3 and cells[5] in fitting.MODELS, cells
