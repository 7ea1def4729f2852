"""The package's shape: what the wheel holds, no import side effects, dependencies one way."""

import ast
import os
import pathlib
import subprocess
import sys
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("diffphong", "fitting")


def _clean_env() -> dict:
    """This environment without JAX's or diffphong's own settings, for a child process."""
    return {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "DIFFPHONG_"))}


def test_importing_the_packages_leaves_jax_config_unchanged():
    code = (
        "import jax; before = dict(jax.config.values)\n"
        "import diffphong, fitting\n"
        "after = dict(jax.config.values)\n"
        "print(sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k)))\n"
    )
    env = _clean_env()
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True,
                            env=env, cwd=ROOT)
    assert result.stdout.strip() == "[]"


def test_enable_compilation_cache_sets_the_three_documented_values(tmp_path):
    code = (
        "import jax, diffphong, pathlib, sys\n"
        "before = dict(jax.config.values)\n"
        "print(diffphong.enable_compilation_cache(sys.argv[1]))\n"
        "print(sorted(k for k in before if before[k] != jax.config.values[k]))\n"
    )
    env = _clean_env()
    folder = tmp_path / "cache"
    result = subprocess.run([sys.executable, "-c", code, str(folder)], capture_output=True, text=True, timeout=120,
                            check=True, env=env, cwd=ROOT)
    path, changed = result.stdout.strip().splitlines()
    assert path == str(folder) and folder.is_dir()
    assert changed == ("['jax_compilation_cache_dir', 'jax_compilation_cache_max_size', "
                       "'jax_persistent_cache_min_compile_time_secs']")


def _imports(path: pathlib.Path, top_level_only: bool) -> set[str]:
    """Modules `path` imports (absolute names), at module level only or anywhere."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
    return out


def _modules() -> dict[str, pathlib.Path]:
    return {".".join(p.relative_to(ROOT).with_suffix("").parts): p for pkg in PACKAGES for p in (ROOT / pkg).glob("*.py")}


def test_importing_the_fitter_leaves_optimistix_unloaded():
    """optimistix and lineax (half a second of import) load only where a solve is traced: a
    command line running stored programs never pays for them (fitting._fit.RESULT_NAMES)."""
    code = ("import sys, fitting, fitting._cli_fit, fitting._cli_demo, fitting._many, fitting._select\n"
            "print(sorted(m for m in ('optimistix', 'lineax') if m in sys.modules))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True,
                            env=_clean_env(), cwd=ROOT)
    assert result.stdout.strip() == "[]"


def test_the_renderer_never_imports_the_fitter():
    offenders = [name for name, path in _modules().items()
                 if name.startswith("diffphong.") and not name.startswith("diffphong._cli")
                 and any(m == "fitting" or m.startswith("fitting.") for m in _imports(path, top_level_only=False))]
    assert offenders == []
    # The command line names the fitter's commands in its table, as strings, and imports them on use.
    cli = _imports(ROOT / "diffphong" / "_cli.py", top_level_only=False)
    assert not any(m.startswith("fitting") for m in cli)


def test_no_import_cycle_between_files_at_module_level():
    modules = _modules()
    graph = {name: {m for m in _imports(path, top_level_only=True) if m in modules and m != name}
             for name, path in modules.items()}
    for name in graph:  # `import diffphong` runs diffphong/__init__.py
        graph[name] |= {m + ".__init__" for m in list(graph[name]) if m + ".__init__" in modules}
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in graph[node]:
            if state.get(nxt) == 1 and not nxt.endswith("__init__"):
                pytest.fail(f"import cycle: {' -> '.join(stack + [node, nxt])}")
            if nxt not in state:
                visit(nxt, stack + [node])
        state[node] = 2

    for name in graph:
        if name not in state:
            visit(name, [])


def test_wheel_holds_the_library_and_its_data_only(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path), str(ROOT)], check=True, capture_output=True, timeout=600)
    (wheel,) = tmp_path.glob("diffphong-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"diffphong", "fitting"}
    assert {"diffphong/data/default.toml", "diffphong/data/sphere.obj", "diffphong/data/cylinder.obj"} <= set(names)
    assert not [n for n in names if any(w in n for w in ("bench", "_gl", "stability", "tests/"))]


def test_the_fitter_uses_the_renderers_public_names():
    # The command-line modules share the CLI's private helpers; the library itself uses public names only.
    reach = {name: sorted(m for m in _imports(path, top_level_only=False) if m.startswith("diffphong._"))
             for name, path in _modules().items() if name.startswith("fitting.") and not name.startswith("fitting._cli")}
    assert {name: r for name, r in reach.items() if r} == {}


def test_the_readmes_ten_lines_run_outside_the_checkout(tmp_path):
    """The README's "API in ten lines", as written there, from a folder with no `data/` beside it:
    its mesh is package data. It recovers the material it rendered (0.2, (0.7, 0.4, 0.3), 0.5, 30)."""
    import re

    block = re.search(r"## The API in ten lines\n\n```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert block is not None, "README.md has no 'The API in ten lines' python block"
    code = block.group(1)
    assert len([line for line in code.splitlines() if line.strip()]) <= 10
    env = _clean_env()
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env,
                            cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.splitlines()
    assert lines[0].startswith("model rgb, solver lm: success"), lines[0]
    values = dict(re.findall(r"^\s*(\w+) = (\S+)  \+/-", result.stdout, re.M))
    truth = {"ra_r": 0.2, "ra_g": 0.2, "ra_b": 0.2, "rd_r": 0.7, "rd_g": 0.4, "rd_b": 0.3,
             "rs_r": 0.5, "rs_g": 0.5, "rs_b": 0.5, "h": 30.0}
    assert {k: float(v) for k, v in values.items()} == pytest.approx(truth, rel=1e-5)
