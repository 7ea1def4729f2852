"""The fast command line's caches, batched fit_many and the progress line."""

import io
import json
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

import diffphong as dp
import fitting
from diffphong import _programs
from diffphong._cli import main
from fitting import _progress

from helpers import Case, case_scene, load_case_mesh

ROOT = pathlib.Path(__file__).resolve().parents[1]
CASE = Case("sphere.obj", "phong", "phong", "gray", "two-coloured", size=24)
TRUTHS = [dict(ra=0.2, rd=0.6, rs=0.5, h=20.0), dict(ra=0.3, rd=0.4, rs=0.8, h=60.0), dict(ra=0.1, rd=0.7, rs=0.3, h=8.0)]


@pytest.fixture(scope="module")
def scene():
    return case_scene(CASE, load_case_mesh(CASE))


def _targets(scene, noise):
    rng = np.random.default_rng(3)
    return [np.asarray(dp.render(scene, dp.Material(**t))) + rng.normal(0, noise, (24, 24, 3)) for t in TRUTHS]


def _assert_same(a, b, tol=1e-12, se=None):
    """Same verdict; parameters within `tol` relative (or `se` standard errors: a vmapped solve
    rounds differently, so on noisy data it may stop a step earlier or later at the same minimum)."""
    assert a.success == b.success and a.message == b.message
    for k, v in b.params.items():
        bound = tol * abs(v) if se is None else se * b.stderr[k]
        assert abs(a.params[k] - v) <= bound, (k, a.params[k], v)
        if se is not None:
            continue
        assert abs(a.stderr[k] - b.stderr[k]) <= 1e-9 * abs(b.stderr[k]) or a.stderr[k] == b.stderr[k]


@pytest.mark.parametrize("batch", ["serial", "threads", "vmap"])
def test_fit_many_matches_one_by_one_fits_and_fails_alone(scene, batch):
    targets = _targets(scene, 0.01)
    zero = np.zeros((24, 24, 3))
    problems = [(targets[0], scene), (zero, scene), (targets[1], scene), (targets[2], scene)]
    # The serial and threads batches are fit calls: one model is enough there; vmap batches
    # the default model="auto" ladder, rung by rung.
    kw = dict(model="gray") if batch != "vmap" else {}
    results = fitting.fit_many(problems, batch=batch, **kw)
    alone = [fitting.fit(t, scene, **kw) for t in targets]
    for r, a in zip([results[0], results[2], results[3]], alone):
        if batch != "vmap":
            _assert_same(r, a)  # the same programs on the same inputs
        else:
            _assert_same(r, a, se=1e-6)
    assert not results[1].success and "zero on every pixel" in results[1].message
    assert fitting.fit_many([(zero, scene)], batch=batch, **kw)[0].message == results[1].message


def test_fit_many_passes_a_scenes_terms_once_to_a_batched_program(scene, monkeypatch):
    """`batch="map"`: the leaves one object in every call of a batch (the scene's terms) go to the
    program once, unstacked; the targets are stacked. The fits equal one-by-one fits (to a
    millionth of a standard error: the batched solve rounds differently)."""
    from fitting import _batch

    seen = []
    original = _batch._program

    def spy(signature, fun, size, mode, chunk, x64, shared, tree, batched, common):
        seen.append((signature[0], size, shared, [np.shape(x) for x in batched], [np.shape(x) for x in common]))
        return original(signature, fun, size, mode, chunk, x64, shared, tree, batched, common)

    monkeypatch.setattr(_batch, "_program", spy)
    targets = _targets(scene, 0.01)
    results = fitting.fit_many([(t, scene) for t in targets], batch="map", model="gray")
    solves = [s for s in seen if s[0] == "solve"]
    assert solves, seen
    for _, size, shared, batched, common in solves:
        assert size == 4 and any(shared) and not all(shared)
        assert all(shape[0] == size for shape in batched)  # stacked: the targets, weights, starts, constants
        rows = results[0].num_residuals // 3
        assert any(len(shape) == 2 and shape[1] >= rows for shape in common)  # the terms, (3, P) and (J, P)
    for r, t in zip(results, targets):
        _assert_same(r, fitting.fit(t, scene, model="gray"), se=1e-6)


def test_fit_many_batches_rgb_like_fit(scene):
    targets = _targets(scene, 0.005)[:2]
    for kw in (dict(model="rgb"),):
        results = fitting.fit_many([(t, scene) for t in targets], batch="vmap", **kw)
        for r, t in zip(results, targets):
            a = fitting.fit(t, scene, **kw)
            assert r.model == a.model
            _assert_same(r, a, se=1e-6)


def test_a_first_fit_compiles_its_solve_in_a_thread_beside_the_start(scene, monkeypatch):
    """A fit of new shapes traces and compiles its solve in the compile thread (`_fit._prefetch`)
    while the start is computed, once; the fit equals one with the solve compiled in line."""
    import threading

    from fitting import _fit

    target = _targets(scene, 0.01)[0]
    traced = []
    original = _fit._solve
    monkeypatch.setattr(_fit, "_solve", lambda *a, **k: traced.append(threading.current_thread().name) or original(*a, **k))
    monkeypatch.setattr(_fit, "_COMPILED", _fit._LRU(32))
    threaded = fitting.fit(target, scene, model="gray")
    again = fitting.fit(target, scene, model="gray")
    assert len(traced) == 1 and traced[0].startswith("fitting-compile"), traced
    assert threaded.compile_seconds > 0 and again.compile_seconds == 0.0
    monkeypatch.setattr(_fit, "_COMPILED", _fit._LRU(32))
    monkeypatch.setattr(_fit, "_prefetch", lambda *a: None)
    inline = fitting.fit(target, scene, model="gray")
    assert len(traced) == 2 and traced[1] == threading.current_thread().name
    for r in (threaded, again):
        _assert_same(r, inline, tol=0)


def test_the_ladder_queues_every_rungs_solve_before_its_first_start(scene, monkeypatch):
    """model="auto" fits every rung: their programs are queued in the compile thread at once
    (`_fit.prefetch_solves`), so that each compiles while the rungs before it start and run. The
    rungs with h share their family's solve (`fitting._model.family`), the matte ones are solved
    exactly (`_fit._exact`, no start), and the starts of the two above gray (`_fit.prefetch_starts`)
    are queued too: the five rungs compile six programs, once each, all but gray's start grid in
    the thread, and the fit equals one whose programs compile beside their own starts."""
    import threading

    from fitting import _fit, _select

    target = _targets(scene, 0.01)[1]
    traced, seen = [], []
    solve, exact, start = _fit._solve, _fit._exact, _fit._start

    def spy(name, fun):
        def program(*a, **k):
            traced.append((name, k["cfg"].model, threading.current_thread().name))
            return fun(*a, **k)

        return program

    def spy_start(name, *a, **k):  # what is queued or compiled when the first rung with a start starts
        seen.append({key[1].model for key in list(_fit._PENDING) if key[0] in ("solve", "exact")}
                    | {m for _, m, _ in traced})
        return start(name, *a, **k)

    def spy_compile_start(key, *a):  # the starts at the rung below's h (`prefetch_starts`)
        traced.append((key[0], key[1][0], threading.current_thread().name))  # key[1]: (model, x64)
        return compile_start(key, *a)

    compile_start = _fit._compile_start
    monkeypatch.setattr(_fit, "_solve", spy("solve", solve))
    monkeypatch.setattr(_fit, "_exact", spy("exact", exact))
    monkeypatch.setattr(_fit, "_start", spy_start)
    monkeypatch.setattr(_fit, "_compile_start", spy_compile_start)
    monkeypatch.setattr(_fit, "_COMPILED", _fit._LRU(32))
    queued = fitting.fit(target, scene)
    assert seen[0] == {"rgb", "diffuse", "rgb-diffuse"}, seen
    assert sorted(t[:2] for t in traced) == [("exact", "diffuse"), ("exact", "rgb-diffuse"), ("grid_start", "gray"),
                                             ("linear_start", "rgb"), ("linear_start", "rgb-white-specular"),
                                             ("solve", "rgb")], traced
    # All in the thread but gray's start grid, which the main thread compiles beside the solve.
    assert all(name.startswith("fitting-compile") == (kind != "grid_start") for kind, _, name in traced), traced
    monkeypatch.setattr(_fit, "_COMPILED", _fit._LRU(32))
    monkeypatch.setattr(_select, "prefetch_solves", lambda *a, **k: None)
    monkeypatch.setattr(_select, "prefetch_starts", lambda *a, **k: None)
    alone = fitting.fit(target, scene)
    assert queued.model == alone.model and queued.candidates == alone.candidates
    _assert_same(queued, alone, tol=0)


@pytest.mark.parametrize("loss", ["l2", "huber"])
def test_a_model_fitted_in_its_familys_program_equals_its_own(scene, monkeypatch, loss):
    """Every model's default solve runs in its family's program, with its ties as data
    (`fitting._fit._plan`), and a matte model's least squares is solved exactly (`_exact`); the
    same fit with the model's own iterative program (as before families, and as other solvers
    still compile): the same parameters to 1e-9 relative and the same standard errors and verdict (measured: within 2e-13 over the default scene's fits at bounds). With
    huber's loss every one of these noisy fits was reported "stopped away from a minimum" (the
    stationarity test read the least-squares gradient): now the four whose minimum the solve reaches succeed."""
    from fitting import _fit

    targets = _targets(scene, 0.01)
    family = {m: fitting.fit(targets[i % len(targets)], scene, model=m, loss=loss) for i, m in enumerate(fitting.MODELS)}

    def own(problem, mdl, solver, loss, rtol, max_steps, verbose):
        return _fit._Plan(_fit._config(problem, mdl, solver, loss, rtol, max_steps, verbose))

    monkeypatch.setattr(_fit, "_plan", own)
    for i, m in enumerate(fitting.MODELS):
        alone = fitting.fit(targets[i % len(targets)], scene, model=m, loss=loss)
        # Under huber's loss, diffuse (a misfit of these specular targets) stops from its default start
        # where the loss still falls (0.1335; other starts reach 0.1295): rightly not a success.
        assert alone.success or (loss, m) == ("huber", "diffuse"), (m, alone.message)
        _assert_same(family[m], alone, tol=1e-9)


def test_stored_programs_give_the_same_fit_in_a_later_process_state(tmp_path, scene, monkeypatch):
    target = _targets(scene, 0.01)[0]
    from fitting import _fit, _problem

    plain = fitting.fit(target, scene, model="rgb")
    monkeypatch.setattr(_fit, "_COMPILED", _fit._LRU(32))  # else this process's compiled solve is reused
    monkeypatch.setattr(_problem, "_RASTERIZED", _problem._LRU(4))  # and its rasterization
    monkeypatch.setattr(_problem, "_TERMS", {})
    with _programs.program_cache(tmp_path):
        first = fitting.fit(target, scene, model="rgb")  # exports and stores the programs
    stored = sorted(p.name.split("-")[0] for p in (tmp_path / "diffphong-programs").glob("*.bin"))
    assert {"grid_start", "solve", "terms", "rasterize"} <= set(stored)
    # Every parameter is far from its bound: the second program (the finish there) is not needed.
    assert "finish" not in stored and first.params["rs_r"] > 0.1 and first.params["h"] > 2
    monkeypatch.setattr(_programs, "_LOADED", {})  # as a fresh process: read them back from disk
    monkeypatch.setattr(_fit, "_COMPILED", _fit._LRU(32))
    monkeypatch.setattr(_problem, "_RASTERIZED", _problem._LRU(4))  # and nothing reused
    monkeypatch.setattr(_problem, "_TERMS", {})
    with _programs.program_cache(tmp_path):
        second = fitting.fit(target, scene, model="rgb")
    for r in (first, second):
        _assert_same(r, plain, tol=0)
    assert _programs.program_dir() is None  # the cache is on only inside the block


def test_a_fit_of_the_same_scene_object_reuses_its_rasterization_and_terms(scene):
    from fitting._problem import build_problem

    kw = dict(shading="phong", specular="phong", interpolation="perspective", two_sided=False, weights=None)
    target = _targets(scene, 0.01)[0]
    first = build_problem(target, scene, mask=None, **kw)
    again = build_problem(target * 1.5, scene, mask=None, **kw)  # another target, the same counted pixels
    assert again.terms is first.terms
    mask = np.ones(target.shape[:2])
    mask[:12] = 0
    half = build_problem(target, scene, mask=mask, **kw)  # other pixels: terms of their own
    assert half.terms is not first.terms and half.num_residuals < first.num_residuals
    twin = dp.Scene(scene.mesh, scene.camera, scene.lights, scene.ambient)  # equal, but another object
    fresh = build_problem(target, twin, mask=None, **kw)
    assert fresh.terms is not first.terms
    for a, b in zip(jax.tree.leaves(fresh.terms), jax.tree.leaves(first.terms)):
        np.testing.assert_array_equal(a, b)  # the reused terms are those a new computation gives
    gouraud = build_problem(target, twin, mask=None, **{**kw, "shading": "gouraud"})
    assert gouraud.terms is not fresh.terms  # the options are part of the match


def test_fitting_programs_compile_with_diffphongs_options_and_fall_back_to_xlas(monkeypatch):
    import jax.numpy as jnp

    on_cpu = jax.default_backend() == "cpu"
    assert dp.compiler_options() == (_programs.CPU_OPTIONS if on_cpu else None)

    @dp.jit(static_argnums=1)
    def f(x, k):
        return jnp.exp(x) * k

    x = np.linspace(-3.0, 3.0, 7)
    expected = np.exp(x) * 2
    assert np.allclose(f(x, 2), expected, rtol=1e-12)
    # Inside another trace it is an ordinary jit (JAX takes options on the outermost one only).
    assert np.allclose(jax.jit(lambda y: f(y, 2))(x), expected, rtol=1e-12)
    assert np.allclose(jax.vmap(lambda y: f(y, 2))(x), expected, rtol=1e-12)
    assert np.allclose(f.lower(x, 2).compile()(x), expected, rtol=1e-12)
    # An XLA that rejects an option: diffphong compiles with XLA's own defaults.
    monkeypatch.setattr(_programs, "CPU_OPTIONS", {"xla_no_such_option_here": True})
    _programs._options_for.cache_clear()
    try:
        assert dp.compiler_options() is None
        assert np.allclose(dp.jit(lambda y: f(y, 2))(x), expected, rtol=1e-12)
    finally:
        _programs._options_for.cache_clear()


def test_the_key_changes_with_the_sources(tmp_path, monkeypatch):
    a = _programs.fingerprint()
    monkeypatch.setattr(_programs, "_source_hash", lambda d: "edited")
    assert _programs.fingerprint() != a


def test_mesh_cache_skips_the_parser_and_keeps_the_checks(tmp_path, monkeypatch):
    obj = tmp_path / "tri.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    plain = dp.load_mesh(obj)
    with _programs.program_cache(tmp_path / "cache"):
        first = dp.load_mesh(obj)
        import trimesh

        monkeypatch.setattr(trimesh, "load_scene", lambda *a, **k: pytest.fail("parsed again"))
        second = dp.load_mesh(obj)
        monkeypatch.undo()
        with pytest.raises(dp.MeshError, match="tri.obj: .*crease_angle"):
            dp.load_mesh(obj, crease_angle=-5)  # Mesh's own check, message as without the cache
    for m in (first, second):
        np.testing.assert_array_equal(m.vertices, plain.vertices)
        np.testing.assert_array_equal(m.faces, plain.faces)
        np.testing.assert_array_equal(m.vertex_normals, plain.vertex_normals)
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 4\n")  # new content: a new key
    with _programs.program_cache(tmp_path / "cache"):
        assert dp.load_mesh(obj).num_vertices == 3


@pytest.fixture
def fit_args(tmp_path):
    scene_file = tmp_path / "scene.toml"
    text = (ROOT / "tests" / "test_cli_fit.py").read_text().split('SCENE = """')[1].split('"""')[0]
    scene_file.write_text(text.format(mesh=(ROOT / "data" / "meshes" / "sphere.obj").as_posix()))
    target = tmp_path / "target.exr"
    assert main(["render", str(scene_file), "-o", str(target)]) == 0
    return ["fit", str(target), "--scene", str(scene_file), "--solver", "dogleg", "--json", str(tmp_path / "o.json"),
            "--force"]


def test_a_fresh_process_runs_the_stored_programs_the_zbuffer_one_too(fit_args, tmp_path):
    # The rasterize program calls diffphong's FFI z-buffer: it is exported like the others and
    # the kernel registered before a later process runs it from the file.
    args = [a for a in fit_args if a not in ("--solver", "dogleg")] + ["--model", "rgb"]
    out = pathlib.Path(args[args.index("--json") + 1])
    env = {**os.environ, "DIFFPHONG_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    runs, stamps = [], []
    for _ in range(2):
        subprocess.run([sys.executable, "-m", "diffphong", *args], env=env, check=True, capture_output=True, timeout=600)
        runs.append(json.loads(out.read_text()))
        stored = sorted((tmp_path / "cache" / "diffphong-programs").iterdir())
        stamps.append({p.name: p.stat().st_mtime_ns for p in stored})
    assert {"rasterize", "terms", "grid_start", "solve"} <= {name.split("-")[0] for name in stamps[0]}
    assert not [name for name in stamps[0] if name.endswith(".unexportable")]
    assert stamps[1] == stamps[0]  # read back, not exported again
    assert runs[0]["success"] and runs[1]["params"] == runs[0]["params"]


@pytest.mark.parametrize("tty, quiet, shown", [(True, False, True), (False, False, False), (True, True, False)])
def test_cli_fit_shows_progress_only_on_a_terminal(fit_args, capsys, monkeypatch, tty, quiet, shown):
    monkeypatch.setattr(_progress, "DELAY", 0.0)
    capsys.readouterr()
    monkeypatch.setattr(type(__import__("sys").stderr), "isatty", lambda self: tty, raising=False)
    assert main(fit_args + (["--quiet"] if quiet else [])) == 0
    err = capsys.readouterr().err
    assert ("diffphong: fitting" in err) == shown, err
    assert json.loads(pathlib.Path(fit_args[fit_args.index("--json") + 1]).read_text())["success"]


def test_progress_line_waits_and_is_cleared():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    stream = Tty()
    with _progress.progress("work", stream=stream, delay=10.0):
        pass
    assert stream.getvalue() == ""  # shorter than the delay: nothing
    with _progress.progress("work", stream=stream, delay=0.0):
        import time

        time.sleep(0.3)
    assert "work ... " in stream.getvalue() and stream.getvalue().endswith("\r")


def test_progress_line_shows_the_latest_stage_over_the_line_before():
    import time

    class Tty(io.StringIO):
        def isatty(self):
            return True

    _progress.stage("nobody listens")  # outside a progress block: nothing happens
    stream = Tty()
    with _progress.progress("work", stream=stream, delay=0.0):
        _progress.stage("a long stage name (1 of 2)")
        time.sleep(0.3)
        _progress.stage("short (2 of 2)")
        time.sleep(0.3)
    writes = stream.getvalue().split("\r")
    first = next(w for w in writes if w.startswith("work a long stage name (1 of 2) ... "))
    second = next(w for w in writes if w.startswith("work short (2 of 2) ... "))
    assert len(second) == len(first)  # padded over the longer line before it
    assert "nobody" not in stream.getvalue()


@pytest.mark.parametrize("case", [Case("sphere.obj", "phong", "phong", "gray", "two-coloured", size=160),
                                  Case("sphere.obj", "gouraud", "blinn", "rgb", "two-coloured", size=160)],
                         ids=lambda c: c.id)
def test_sampled_start_reaches_the_optimum_of_the_all_pixel_start(case):
    """Above 8,192 pixels the start grid scores a sample (`fitting._linear.start_sample`): the fit
    from it must reach the optimum of a fit started where the grid scored every pixel."""
    import jax.numpy as jnp

    from fitting._fit import H_GRID
    from fitting._linear import GRID_ROWS, solve_linear
    from fitting._model import get_model
    from fitting._problem import build_problem

    from helpers import case_problem, case_truth, relative_errors

    scene, _, target = case_problem(case)
    kw = dict(shading=case.shading, specular=case.specular)
    problem = build_problem(target, scene, interpolation="perspective", two_sided=False, mask=None, weights=None, **kw)
    assert sum(v.pixels.size for v in problem.views) > 2 * GRID_ROWS  # the sample is in use (fitting._linear.start_sample)
    model = get_model(case.model)
    # The old start: NNLS at each h of the grid, scored on every pixel.
    fits = [solve_linear(model, problem.terms, problem.target, problem.weight, jnp.asarray(h)) for h in H_GRID]
    best = int(np.argmin([float(rss) for _, rss in fits]))
    theta = np.concatenate([np.asarray(fits[best][0]) * problem.scale, [H_GRID[best]]])
    full = fitting.fit(target, scene, model=case.model, init=model.material(theta), **kw)
    sampled = fitting.fit(target, scene, model=case.model, **kw)
    assert full.success and sampled.success
    for name, value in full.params.items():
        assert abs(sampled.params[name] - value) <= 1e-10 * abs(value), (name, sampled.params[name], value)
    assert max(relative_errors(sampled.params, case_truth(case)).values()) < 1e-10


def test_host_row_helpers_match_numpy():
    """`put_rows` (a one-field view per row) is numpy's row-wise fancy assignment; `_median`
    (one single-pivot partition) is `np.median`, for odd and even sizes."""
    from fitting._problem import put_rows
    from fitting._verdict import _median

    rng = np.random.default_rng(0)
    for dtype in (np.float64, np.float32):
        out, expected = np.full((50, 3), np.nan, dtype), np.full((50, 3), np.nan, dtype)
        pixels, rows = rng.choice(50, 17, replace=False), rng.normal(size=(17, 3))
        put_rows(out, pixels, rows)
        expected[pixels] = rows
        np.testing.assert_array_equal(out, expected)
    for size in (1, 2, 7, 10, 1001, 1000):
        a = rng.normal(size=size)
        assert _median(a) == np.median(a)


def test_host_buffers_for_the_device_are_aligned_and_padded_with_zeros():
    """`_aligned` starts every buffer on a 64-byte boundary (what lets the CPU device share it
    instead of copying); `_padded` is the rows followed by zero rows, as `np.pad` writes it."""
    from fitting._problem import ALIGNMENT, _aligned, _padded

    rng = np.random.default_rng(1)
    for shape, dtype in (((5120,), np.int32), ((7, 3), np.float32), ((1, 3), np.float64), ((40960, 3), np.float64)):
        assert _aligned(shape, dtype).ctypes.data % ALIGNMENT == 0 and _aligned(shape, dtype).shape == shape
    for n, rows, dtype in ((5, 8, np.float64), (17, 32, np.float32), (8, 8, np.float64)):
        a = rng.normal(size=(n, 3))
        out = _padded(a, rows, dtype)
        np.testing.assert_array_equal(out, np.pad(a, ((0, rows - n), (0, 0))).astype(dtype))
        assert out.dtype == dtype and out.ctypes.data % ALIGNMENT == 0


@pytest.mark.parametrize("model_name, loss, masked", [("gray", "l2", False), ("rgb", "l2", False),
                                                      ("diffuse", "l2", False), ("gray", "huber", False),
                                                      ("gray", "l2", True), ("rgb", "l2", True)])
def test_the_answer_from_the_solvers_last_pass_matches_a_pass_at_the_answer(model_name, loss, masked):
    """The solve reads J^T J, J^T r, the peak specular term and the residual at its answer from
    the LM state's last accepted pass (least squares): equal to a closed-form pass there to
    1e-12, and so is the rest of the `Solved`, whose image is the residual plus the target
    with unit weights (no mask: the pass applies no weights either) and a pass for the image
    alone with a per-channel mask (values of a counted pixel that do not count: the image
    there is the model's). A robust loss's state holds the robust residuals' equations: it
    makes the full pass."""
    import jax.numpy as jnp

    from fitting import _fit
    from fitting._model import get_model
    from fitting._problem import build_problem

    with jax.enable_x64(True):
        scene = case_scene(CASE, load_case_mesh(CASE))
        truth = dict(ra=0.2, rd=[0.6, 0.5, 0.4], rs=[0.5, 0.4, 0.6], h=20.0)
        rng = np.random.default_rng(5)
        target = np.asarray(dp.render(scene, dp.Material(**truth))) + rng.normal(0, 0.01, (24, 24, 3))
        mask = (rng.uniform(size=(24, 24, 3)) > 0.2) if masked else None
        problem = build_problem(target, scene, shading="phong", specular="phong", interpolation="perspective",
                                two_sided=False, mask=mask, weights=None)
        assert problem.unit_weight == (not masked)
        model = get_model(model_name)
        cfg = _fit._Config(model_name, "lm", loss, 1e-10, 256, False, problem.unit_weight)
        theta0 = _fit._start(model_name, problem)
        consts = np.asarray([0.02, 100 * np.finfo(np.float64).eps * problem.weighted_peak])
        args = (problem.terms, problem.target, problem.weight, theta0, consts)
        out = jax.jit(lambda *a: _fit._solve(*a, cfg=cfg))(*args)
        ref = jax.jit(lambda t, x: _fit._answer(model, cfg, t, problem.target, problem.weight,
                                                jnp.asarray(0.02), x, out.result, out.steps))(problem.terms, out.theta)
    assert int(out.steps) > 1
    # J^T r at an optimum is a sum that cancels to its rounding: it is compared against the size
    # of its summands, |J| |r| (~50 ulps of it), not its own.
    summands = np.sqrt(np.max(np.diag(np.asarray(ref.jtj))) * float(ref.rss))
    for name in ("jtj", "grad", "rss", "loss", "peak", "fitted"):
        a, b = np.asarray(getattr(out, name)), np.asarray(getattr(ref, name))
        atol = 1e-14 * summands if name == "grad" else 1e-12 * np.max(np.abs(b))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=atol, err_msg=name)


def test_start_sample_takes_strided_rows_and_evenly_spaced_counted_highlights():
    """`fitting._linear.start_sample` against the rule written out: `rows` rows `i P // rows`
    (exactly `rows` of them, for any `P`: one start program for every size), then `rows / 4` of
    the bright rows with a counted value (a row with no weight is left out),
    evenly spaced among them, or all of them with the unused slots not counting; small
    problems are not sampled."""
    from fitting._linear import start_sample

    rows, p = 64, 1000
    bright = np.zeros(p, bool)
    bright[[5, 7, 300, 301, 302, 303, 640, 641, 642, 643, 700, 701, 702, 703, 704, 705, 706, 900, 901, 902]] = True
    weight = np.ones((p, 3))
    weight[7] = 0  # a bright row that does not count
    weight[300] = (0, 0.5, 0)  # one counted value is enough
    pixels, used = start_sample(bright, weight, rows)
    strided = [i * p // rows for i in range(rows)]
    assert len(strided) == rows and len(set(strided)) == rows
    counted = [5, 300, 301, 302, 303, 640, 641, 642, 643, 700, 701, 702, 703, 704, 705, 706, 900, 901, 902]
    highlight = [counted[i] for i in (0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 13, 14, 15, 16, 17)]  # i * 19 // 16
    assert pixels.tolist() == strided + highlight and used.all()
    bright[:] = False
    bright[[10, 20]] = True
    pixels, used = start_sample(bright, weight, rows)
    assert pixels.tolist() == strided + [10, 20] + [0] * 14
    assert used.tolist() == [True] * (len(strided) + 2) + [False] * 14
    assert start_sample(bright[: 2 * rows], weight[: 2 * rows], rows) is None


def test_refined_h_is_the_vertex_of_the_parabola_in_log_h():
    """`_refined` on an RSS exactly quadratic in `log h` returns its minimum; at the grid's ends
    it keeps the best grid point; other triples give the vertex of their parabola."""
    import jax.numpy as jnp

    from fitting._fit import H_GRID
    from fitting._linear import _refined

    hs = jnp.asarray(H_GRID)
    step = np.log(H_GRID[1] / H_GRID[0])
    for h0 in (3.7, 35.0, 240.0):
        rss = 2.0 + 5.0 * (np.log(H_GRID) - np.log(h0)) ** 2
        assert float(_refined(hs, jnp.asarray(rss))) == pytest.approx(h0, rel=1e-12)
    rss = (np.log(H_GRID) - np.log(0.5)) ** 2  # the minimum below the grid: its first point
    assert float(_refined(hs, jnp.asarray(rss))) == H_GRID[0]
    # A kink 0.3 steps above grid point 10: the triple (1.3, 0.3, 0.7) steps has its vertex at
    # 0.5 (1.3 - 0.7) / (1.3 - 0.6 + 0.7) = 3/14 of a step.
    rss = np.abs(np.log(H_GRID) - np.log(H_GRID[10]) - 0.3 * step)
    assert float(_refined(hs, jnp.asarray(rss))) == pytest.approx(H_GRID[10] * np.exp(3 / 14 * step), rel=1e-12)
    rss = np.minimum(np.abs(np.arange(25) - 10), np.abs(np.arange(25) - 11)) ** 2.0  # a tie: halfway
    assert float(_refined(hs, jnp.asarray(rss))) == pytest.approx(np.sqrt(H_GRID[10] * H_GRID[11]), rel=1e-12)


def test_refined_start_is_nearer_the_optimum_than_the_grid_point():
    """The default start on a noise-free sphere (h = 35, between grid points 31.6 and 42.2)
    refines h, by a parabola through the grid's points and a second through points an eighth of
    a grid step apart, to within 0.03% of the truth, and the fit from it needs fewer steps than
    from the best grid point's NNLS solution (measured: h 34.9944; 4 steps against 6). Both
    reach the optimum to the solver's tolerance (rtol 1e-10)."""
    from benchmarks.fit import Problem

    from fitting._fit import H_GRID, _start
    from fitting._linear import solve_linear
    from fitting._model import get_model
    from fitting._problem import build_problem

    with jax.enable_x64(True):
        p = Problem("sphere", 128, "gray", "phong", "float64")
        problem = build_problem(p.target, p.scene, shading="phong", specular="phong", interpolation="perspective",
                                two_sided=False, mask=None, weights=None)
        theta = np.asarray(_start("gray", problem))
        assert abs(theta[-1] - 35.0) < 0.01, theta
        model = get_model("gray")
        grid = [solve_linear(model, problem.terms, problem.target, problem.weight, np.float64(h)) for h in H_GRID]
        best = int(np.argmin([float(r) for _, r in grid]))
        assert H_GRID[best] == pytest.approx(31.6227766)
        coarse = np.concatenate([np.asarray(grid[best][0]) * problem.scale, [H_GRID[best]]])
        fine = fitting.fit(p.target, p.scene, shading="phong", model="gray")
        from_grid = fitting.fit(p.target, p.scene, shading="phong", model="gray", init=model.material(coarse))
    assert fine.success and from_grid.success and fine.num_steps < from_grid.num_steps
    for name, value in from_grid.params.items():
        assert fine.params[name] == pytest.approx(value, rel=1e-10)


def _reference_goodness(residuals, peak, robust=False):
    """The verdict's statistics written out (`fitting._verdict`'s docstring): each window summed
    offset by offset, no crop; the noise's 3x3-mean variance from the 3x3 sums at taps 4 apart;
    `robust`: the structure without the residuals beyond 5 deviations, counted as outliers."""
    mask = np.outer([1, -2, 1], [1, -2, 1])
    views, sigma_r, box_r, squares, count = [], [], [], 0.0, 0

    def shifted(a, i, j, pad):
        h, w = a.shape[0] - 2 * pad, a.shape[1] - 2 * pad
        return a[pad + i : pad + i + h, pad + j : pad + j + w]

    def sums(a, weights=np.ones((3, 3)), step=1):
        k = step
        p = np.pad(a, ((k, k), (k, k), (0, 0)))
        return sum(weights[i + 1, j + 1] * shifted(p, i * k, j * k, k) for i in (-1, 0, 1) for j in (-1, 0, 1))

    for e in residuals:
        ok = np.isfinite(e)
        x = np.where(ok, e / peak, 0.0)
        full = sums(ok.astype(int)) == 9
        sigma_r.append(sums(x, mask)[full])
        box_r.append(sums(sums(x), mask, step=4)[sums(full.astype(int), step=4) == 9])
        squares += float(np.sum(x[ok] ** 2))
        count += int(ok.sum())
        views.append((x, ok))
    sigma = 1.4826 * np.median(np.abs(np.concatenate(sigma_r))) / 6
    var_box = (1.4826 * np.median(np.abs(np.concatenate(box_r))) / 6) ** 2 / 81
    correlation = 9 * var_box / sigma**2
    var_box = var_box if 4 < correlation < 400 else sigma**2 / 9  # white unless clearly correlated noise
    num, den, kept_count, dropped = 0.0, 0.0, 0, 0
    for x, ok in views:
        far = ok & (np.abs(x) > 5 * max(sigma, 3 * np.sqrt(var_box))) if robust else np.zeros_like(ok)
        kept = ok & ~far
        s, n = sums(np.where(far, 0, x)), sums(kept.astype(int))
        num += float(np.sum((s / np.maximum(n, 1))[kept] ** 2))
        den += float(np.sum((9 * var_box / np.maximum(n, 1))[kept]))
        kept_count += int(kept.sum())
        dropped += int(far.sum())
    return dict(noise_sigma=sigma * peak, structure=num / den, noise_ratio=np.sqrt(squares / count) / sigma,
                noise_correlation=correlation, systematic=np.sqrt(max(num - den, 0) / kept_count),
                outliers=dropped)


def test_diagnostics_on_the_kept_pixel_layout_match_the_statistics_written_out():
    """A fit's verdict reads crop boxes and 3x3 counts kept per pixel layout (`fitting._result._layout`):
    the same statistics as the formulas written out on the residual images, for a NaN channel, a
    mask, a mask after a fit of other pixels (the kept layout must not be reused) and two views;
    with a robust loss, outliers beyond 5 sigma left out."""
    from benchmarks.fit import Problem

    from fitting import _result
    from fitting._problem import build_problem

    with jax.enable_x64(True):
        p = Problem("sphere", 64, "gray", "phong", "float64")
        rng = np.random.default_rng(1)
        noisy = p.target + rng.normal(0, 0.01, p.target.shape)
        holed = noisy.copy()
        holed[10:20, 30:50, 1] = np.nan
        mask = np.ones(noisy.shape[:2])
        mask[20:30] = 0
        two = ([noisy, holed], [mask, np.ones(noisy.shape[:2])])
        cases = [(noisy, None), (holed, None), (noisy, mask), (noisy, None), (noisy, mask), two]
        for (target, m), robust in [(c, False) for c in cases] + [(cases[1], True), (cases[-1], True)]:
            scenes = [p.scene] * len(target) if isinstance(target, list) else p.scene
            problem = build_problem(target, scenes, shading="phong", specular="phong", interpolation="perspective",
                                    two_sided=False, mask=m, weights=None)
            fitted = 0.98 * np.concatenate([np.take(v.target.reshape(-1, 3), v.pixels, axis=0) for v in problem.views])
            fitted[::97] += 0.3 * problem.peak  # outliers, for the robust rule
            got = _result._goodness(fitted, problem, eps=1e-15, robust=robust)
            want = _reference_goodness(_result._residual_images(fitted, problem.views), problem.peak, robust)
            assert not robust or want["outliers"] > 10
            assert got["outliers"] == (want["outliers"] if robust else 0)
            for name, value in want.items():
                assert got[name] == pytest.approx(value, rel=1e-12), name


@pytest.mark.parametrize("truth_h", [1.0, 1000.0])
def test_the_start_stays_in_the_models_range_of_h_at_the_grids_ends(truth_h):
    """A highlight at either end of the grid (h = 1, h = 1000): the refinement rounds' points
    are centred inside [1, 1000], so the start's h is one of the model's, and it is within a
    hundredth (relative) of the truth (noise-free)."""
    from fitting._fit import _start
    from fitting._problem import build_problem

    with jax.enable_x64(True):
        scene = case_scene(CASE, load_case_mesh(CASE))
        target = np.asarray(dp.render(scene, dp.Material(ra=0.2, rd=0.5, rs=0.4, h=truth_h)))
        problem = build_problem(target, scene, shading="phong", specular="phong", interpolation="perspective",
                                two_sided=False, mask=None, weights=None)
        h = float(np.asarray(_start("gray", problem))[-1])
    assert 1.0 <= h <= 1000.0 and abs(h - truth_h) <= 1e-2 * truth_h, h
