import pathlib

import jax
import pytest

import diffphong

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# As the command line does: a warm persistent cache cuts the suite's time by a third.
diffphong.enable_compilation_cache()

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
