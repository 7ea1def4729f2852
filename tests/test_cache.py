"""The caches on disk: stored programs carry data only, the folder must be the user's own, and
JAX's compiled entries are never read half-written."""

import json
import os
import pathlib
import stat
import subprocess
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp
from diffphong import _cache, _programs

ROOT = pathlib.Path(__file__).resolve().parents[1]


class _Planted:
    """A pickle that creates `marker` when unpickled: what an attacker would store."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _program(x, y):
    frag = dp.Material(ra=x[0], rd=x[1], rs=y, h=x[0] + y)  # an equinox Module of diffphong's in the output
    return {"m": frag, "sum": x.sum() * y, "none": None}, [x * 2.0]


ARGS = (np.array([0.25, 0.5]), np.float64(3.0))


def _check(out):
    """Against the values worked by hand, and the tree the function itself gives."""
    assert jax.tree.structure(out) == jax.tree.structure(_program(*ARGS))
    (d, (double,)) = out
    assert isinstance(d["m"], dp.Material) and d["none"] is None
    for got, want in zip((d["m"].ra, d["m"].rd, d["m"].rs, d["m"].h), (0.25, 0.5, 3.0, 3.25)):
        np.testing.assert_allclose(got, want)  # per channel (Material broadcasts to 3)
    np.testing.assert_allclose(d["sum"], 2.25)
    np.testing.assert_allclose(double, [0.5, 1.0])


def _fresh(monkeypatch, folder):
    """`exported` as a new process would run it (nothing loaded yet), in `folder`."""
    monkeypatch.setattr(_programs, "_LOADED", {})
    with warnings.catch_warnings(record=True) as caught, _programs.program_cache(folder):
        warnings.simplefilter("always")
        out = _programs.exported("probe", _program, ARGS)(*ARGS)
    return out, [str(w.message) for w in caught]


def test_a_stored_program_is_data_and_loads_with_its_tree(tmp_path, monkeypatch):
    out, said = _fresh(monkeypatch, tmp_path)
    _check(out)
    assert said == []
    (path,) = (tmp_path / "diffphong-programs").glob("probe-*.bin")
    head, line, _ = path.read_bytes().split(b"\n", 2)
    assert head == b"diffphong-program" and json.loads(line)["out"]["tuple"][0]["dict"][0][1]["module"] == \
        "diffphong._scene:Material"
    out, said = _fresh(monkeypatch, tmp_path)  # read back: the same values and tree, silently
    _check(out)
    assert said == []


@pytest.mark.parametrize("plant", ["pickle", "json class"])
def test_a_planted_entry_runs_nothing_and_is_reported_and_replaced(tmp_path, monkeypatch, plant):
    import pickle

    _fresh(monkeypatch, tmp_path)
    (path,) = (tmp_path / "diffphong-programs").glob("probe-*.bin")
    marker = tmp_path / "ran"
    if plant == "pickle":
        path.write_bytes(pickle.dumps((_Planted(marker), b"", False)))
    else:  # the format's own header, naming a class outside the trusted packages
        head, line, blob = path.read_bytes().split(b"\n", 2)
        header = json.loads(line)
        header["out"] = {"module": "subprocess:Popen", "fields": {}, "static": {"args": f"touch {marker}"}}
        path.write_bytes(b"\n".join([head, json.dumps(header).encode(), blob]))
    out, said = _fresh(monkeypatch, tmp_path)
    _check(out)
    assert not marker.exists()
    assert len(said) == 1 and str(path) in said[0] and "replaced" in said[0]
    assert path.read_bytes().startswith(b"diffphong-program\n")  # replaced by a good one
    out, said = _fresh(monkeypatch, tmp_path)
    _check(out)
    assert said == [] and not marker.exists()


def test_the_folder_is_made_private(tmp_path):
    folder = tmp_path / "a" / "cache"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _cache.private_folder(folder) == folder
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700


@pytest.mark.parametrize("how", ["group-writable", "world-writable", "another user's"])
def test_a_folder_others_can_write_is_refused_with_one_warning(tmp_path, monkeypatch, how):
    folder = tmp_path / "shared"
    folder.mkdir(mode=0o700)
    if how == "another user's":
        if os.geteuid() != 0:
            pytest.skip("only root can give a folder to another user")
        os.chown(folder, 54321, -1)
    else:
        folder.chmod(0o770 if how == "group-writable" else 0o707)
    monkeypatch.setattr(_cache, "_WARNED", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert dp.enable_compilation_cache(folder) is None
        assert _cache.private_folder(folder) is None
        with _programs.program_cache(folder):
            assert _programs.program_dir() is None
            _check(_programs.exported("probe", _program, ARGS)(*ARGS))
    assert len(caught) == 1 and str(folder) in str(caught[0].message) and "off" in str(caught[0].message)
    assert list(folder.iterdir()) == []  # nothing written there


CHILD = """
import sys, time
import numpy as np
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
import diffphong as dp
folder = dp.enable_compilation_cache(sys.argv[1])
assert folder is not None
while time.time() < float(sys.argv[2]):  # all four start compiling at once
    time.sleep(0.001)
for n in range(6):
    def f(x, n=n):
        for k in range(20):
            x = 0.5 * jnp.sin(x * (k + n + 1.0)) + 0.25 * jnp.cos(x) ** 2
        return x
    x = want = np.linspace(0, 1, 64 + n)
    for k in range(20):
        want = 0.5 * np.sin(want * (k + n + 1.0)) + 0.25 * np.cos(want) ** 2
    np.testing.assert_allclose(np.asarray(jax.jit(f)(x)), want, rtol=1e-12, atol=1e-14)
print("ok")
"""


def test_four_processes_started_at_once_on_an_empty_cache(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "DIFFPHONG_"))}
    start = time.time() + 3.0
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, str(tmp_path / "cache"), str(start)], env=env,
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0 and out.strip() == "ok", err
        assert "persistent compilation cache" not in err, err  # no entry failed to read or write
    entries = tmp_path / "cache" / "xla"
    assert len(list(entries.glob("*-cache"))) >= 6
    # JAX's cache with eviction on, which holds a file lock for every read and write; with
    # eviction off it takes no lock and writes entries in place.
    assert (entries / ".lockfile").exists()
    assert stat.S_IMODE((tmp_path / "cache").stat().st_mode) == 0o700
    assert jax.config.jax_compilation_cache_dir is None  # (the children's setting, not this process's)
