"""Pins the behaviour charted in docs/stability.md (made by `python -m benchmarks stability`)."""

import numpy as np
import pytest

import diffphong as dp
import fitting
from benchmarks.stability import TRUTH, _err, _scene

from helpers import DATA


@pytest.fixture(scope="module")
def sphere():
    return dp.load_mesh(DATA / "sphere.obj")


def test_default_start_succeeds_on_random_scenes(sphere):
    rng = np.random.default_rng(0)
    trials, ok = 100, 0
    for _ in range(trials):
        theta, phi = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.7)
        eye = 3.0 * np.array([np.cos(phi) * np.sin(theta), np.sin(phi), np.cos(phi) * np.cos(theta)])
        lights = ([eye + rng.normal(0, 1.2, 3), eye + rng.normal(0, 1.2, 3)], [1.0, 0.4])
        scene = _scene(sphere, 24, eye=eye, lights=lights)
        truth = dict(ra=rng.uniform(0.1, 0.4), rd=rng.uniform(0.3, 0.8), rs=rng.uniform(0.2, 0.8),
                     h=float(np.exp(rng.uniform(0, np.log(200)))))
        r = fitting.fit(np.asarray(dp.render(scene, dp.Material(**truth))), scene)
        ok += r.success and _err(r.params, truth) < 1e-6
    assert ok / trials >= 0.99, ok


@pytest.mark.parametrize("solver", fitting.SOLVERS)
def test_no_wrong_answer_is_reported_as_a_success_from_far_starts(sphere, solver):
    scene = _scene(sphere, 24)
    rng = np.random.default_rng(1)
    clean = np.asarray(dp.render(scene, dp.Material(**TRUTH)))
    noisy = clean + 0.01 * clean.max() * rng.standard_normal(clean.shape)
    for target, tol in ((clean, 1e-4), (noisy, 0.1)):
        for rs in (0.01, 3.0):
            for h in (1.0, 1000.0):
                r = fitting.fit(target, scene, solver=solver, init=dict(ra=0.5, rd=0.5, rs=rs, h=h), model="gray")
                if r.success:
                    assert _err(r.params, TRUTH) < tol, (solver, rs, h, r.params)
                else:
                    assert r.message


def test_stalled_at_the_bound_h_1_is_reported():
    mesh = dp.load_mesh(DATA / "sphere.obj")
    scene = _scene(mesh, 24)
    rng = np.random.default_rng(2)
    t = np.asarray(dp.render(scene, dp.Material(**TRUTH)))
    noisy = t + 0.01 * t.max() * rng.standard_normal(t.shape)
    far = dict(ra=0.5, rd=0.5, rs=0.01, h=30.0)  # Gauss-Newton's first step throws h onto its bound
    r = fitting.fit(noisy, scene, solver="gauss-newton", init=far, model="gray")
    # Stalled at the bound; the finish's exact profile search near h = 1 (`fitting._fit._exact_at_bounds`)
    # moves it to the end of its bracket, 1 + 8e-3, and no further: the minimum (h ~ 25) lies far beyond.
    assert r.params["h"] <= 1.008 + 1e-9
    assert not r.success and "stopped away from a minimum" in r.message and "along h" in r.message
    r2 = fitting.fit(noisy, scene, solver="gauss-newton", init=far, starts=12, seed=3, model="gray")
    assert r2.success and r2.starts_agreed >= 1  # multi-start is the way out


@pytest.mark.parametrize("h", [1.5, 1000.0])
def test_float32_recovers_h_across_its_range(sphere, h):
    import jax
    import jax.numpy as jnp

    to32 = lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
    scene = jax.tree.map(to32, _scene(sphere, 48))
    truth = dict(TRUTH, h=h)
    target = np.asarray(dp.render(scene, jax.tree.map(to32, dp.Material(**truth))))
    r = fitting.fit(target, scene, model="gray")
    assert r.success and _err(r.params, truth) < 2e-3


def test_every_test_the_docs_cite_exists():
    """docs/stability.md (and benchmarks/stability.py, which writes it), README.md and docs/*.md name
    tests as `tests/FILE.py::NAME`: each must be a test function in that file."""
    import ast
    import pathlib
    import re

    root = pathlib.Path(__file__).resolve().parents[1]
    sources = [root / "README.md", root / "benchmarks" / "stability.py", *sorted((root / "docs").glob("*.md"))]
    cited = {(f.name, m.group(1), m.group(2)) for f in sources
             for m in re.finditer(r"tests/(\w+\.py)::(\w+)", f.read_text())}
    assert any(f == "stability.md" for f, _, _ in cited)  # the pattern still finds the report's citations
    missing = []
    for where, file, name in sorted(cited):
        path = root / "tests" / file
        names = {n.name for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.FunctionDef)} \
            if path.is_file() else set()
        if name not in names:
            missing.append(f"{where} cites tests/{file}::{name}")
    assert missing == []
