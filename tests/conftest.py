import os
import pathlib
import shutil
import tempfile

import xla_flags  # tests/: the flags the tests compile with, set before jax's backend starts

xla_flags.apply()

import jax  # noqa: E402  (after XLA_FLAGS: XLA reads them when its backend starts)
import pytest  # noqa: E402

from diffphong import _cache  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# No persistent compilation cache in the test process: CI's clone starts cold, so it saves
# little (one cache shared by every file: 1,044 s against 1,034 s without, 2026-12-22), and it
# would serialise every compilation (min compile time 0). The command line's child processes
# still use one, private to this test process, so that two test processes never read an
# entry the other is writing and the user's own ~/.cache/diffphong is left alone.
os.environ["DIFFPHONG_CACHE_DIR"] = _CHILD_CACHE = tempfile.mkdtemp(prefix="diffphong-test-cache-")
# The command line called in this process (`_cli.main`) would turn the cache on here too.
_cache.enable_compilation_cache = lambda path=None: None


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_CHILD_CACHE, ignore_errors=True)


SHARED_MESHES = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


@pytest.fixture
def shared_mesh():
    """Path to a mesh in ../shared/meshes; skips the test where it is absent."""

    def get(name: str) -> pathlib.Path:
        path = SHARED_MESHES / name
        if not path.exists():
            pytest.skip(f"{path} not present")
        return path

    return get
