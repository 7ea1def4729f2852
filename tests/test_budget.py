"""The bounded program set: `diffphong.set_program_budget` caps the compiled executables a process keeps."""

import gc

import numpy as np
import pytest

import diffphong as dp
import fitting

from helpers import Case, CompileCounter, case_scene, load_case_mesh

CASE = Case("sphere.obj", "phong", "phong", "gray", "one-white")
TRUTH = dp.Material(ra=0.2, rd=0.6, rs=0.5, h=20.0)


@pytest.fixture(scope="module")
def compiles():
    return CompileCounter()


@pytest.fixture
def budget():
    before = dp.program_budget()
    yield dp.set_program_budget
    dp.set_program_budget(before)


def _maps() -> int:
    with open("/proc/self/maps") as f:
        return sum(1 for _ in f)


def _baseline() -> int:
    """Executables alive after a release: those something outside the caches still holds."""
    dp.release_programs()
    gc.collect()
    return dp.live_programs()


def _scene(size: int):
    return case_scene(Case(CASE.mesh, CASE.shading, CASE.specular, CASE.model, CASE.lights, size=size),
                      load_case_mesh(CASE))


def test_the_budget_is_checked():
    for bad in (0, -3, 2.5, True, "8"):
        with pytest.raises(dp.OptionError, match="positive int"):
            dp.set_program_budget(bad)
    assert dp.program_budget() >= 1


def test_renders_of_many_sizes_keep_at_most_the_budget_alive(budget, compiles):
    budget(2)
    base, maps = _baseline(), []
    start = compiles.n
    for size in range(8, 20, 2):  # 6 image shapes: at least 6 programs, 3x the budget
        image = dp.render(_scene(size), TRUTH)
        assert image.shape == (size, size, 3) and float(np.max(image)) > 0.1
        gc.collect()
        assert dp.live_programs() - base <= 2, size
        maps.append(_maps())
    assert compiles.n - start >= 6  # the sizes did compile: the bound was needed
    # Each executable holds ~100-150 mappings: kept, 6+ of them would add 600-900.
    assert max(maps) - maps[0] <= 3 * 150, maps
    scene = _scene(18)
    dp.render(scene, TRUTH)  # the last size again, perhaps compiled again after a release
    before = compiles.n
    dp.render(scene, TRUTH)
    assert compiles.n == before  # the warm path compiles nothing


def test_fits_of_many_sizes_keep_at_most_the_budget_alive_and_repeats_stay_warm(budget, compiles):
    sizes = (16, 72, 140)  # three size classes of pixels and of rows (`fitting._tiles`)
    targets = {s: np.asarray(dp.render(_scene(s), TRUTH)) for s in sizes}
    scenes = {s: _scene(s) for s in sizes}
    budget(8)  # one gray fit of a new class makes 4-5 programs: three classes pass the budget
    base = _baseline()
    start = compiles.n
    for s in sizes:
        result = fitting.fit(targets[s], scenes[s], model="gray")
        assert result.success and abs(result.params["h"] - 20.0) < 1e-3 * 20.0
        gc.collect()
        assert dp.live_programs() - base <= 8, s
    assert compiles.n - start > 8
    fitting.fit(targets[140], scenes[140], model="gray")
    before = compiles.n
    again = fitting.fit(targets[140], scenes[140], model="gray")
    assert compiles.n == before and again.success  # a repeated fit of a known shape compiles nothing
