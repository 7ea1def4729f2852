"""Traced programs kept across processes: `jax.export` serialisations beside the compilation cache.

JAX's persistent cache skips XLA compilation in a fresh process, but not Python tracing and
lowering, which for a fit (rasterize, terms, start grid, the optimistix solve) costs more than
loading the compiled code. Inside `program_cache(folder)` (the command line enters it),
`exported(name, fun, args)` returns a `jax.jit` function equal to `fun` on arguments shaped like
`args`, backed by the StableHLO of `fun` serialised on first use; later processes deserialise it
(a millisecond) and lower it (tens of milliseconds) instead of tracing `fun` again.

The key holds everything the traced program depends on: `name` and the caller's `static`
options, the argument tree (with the static fields of equinox Modules) and avals, the x64 mode,
the platform, the versions of JAX and the packages around it, and a hash of the source files of
`diffphong` and of `fun`'s own package, so an edited checkout never runs a stale program. Outside
`program_cache`, or for a function JAX cannot export (host callbacks, unregistered custom calls),
`exported` returns `fun` itself (or `jax.jit(fun)` for what cannot be exported). Programs calling
diffphong's own z-buffer kernel are exported too (the kernel is registered before one runs).
"""

import contextlib
import contextvars
import functools
import hashlib
import os
import pathlib
import pickle
import sys
import tempfile
from functools import lru_cache

import jax
import numpy as np

from . import _compiled

_FOLDER: contextvars.ContextVar = contextvars.ContextVar("diffphong_program_cache", default=None)
_LOADED: dict = {}  # key -> jitted program, per process
_VERSIONED = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy")
FORMAT = 2  # bump when the stored layout changes

# XLA's CPU fusion emitters (jaxlib 0.10's default) compile the fitter's programs 1.3-1.7x slower
# than its older loop emitters, and run them no faster: from as fast to 1.3x slower in our runs
# (`python -m benchmarks.compiler_options`; docs/fit-goals.md has one). So diffphong's fitting
# programs are compiled with the loop emitters; see `compiler_options`.
CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def program_dir() -> pathlib.Path | None:
    """The folder of stored programs (and parsed meshes), or `None` outside `program_cache`."""
    return _FOLDER.get()


@contextlib.contextmanager
def program_cache(folder: str | os.PathLike | None):
    """Within this block, keep traced programs and parsed meshes in `folder` (`None`: keep none)."""
    token = _FOLDER.set(None if folder is None else pathlib.Path(folder))
    try:
        yield
    finally:
        _FOLDER.reset(token)


@functools.cache
def _options_for(platform: str) -> tuple:
    if platform != "cpu":
        return ()
    try:  # an XLA that no longer knows the option rejects it: compile with its defaults then
        jax.jit(lambda x: x + 1, compiler_options=CPU_OPTIONS).lower(np.zeros((), np.float32)).compile()
    except Exception:  # noqa: BLE001
        return ()
    return tuple(CPU_OPTIONS.items())


def compiler_options() -> dict | None:
    """The XLA options diffphong's fitting programs compile with on the default backend (`None`: XLA's defaults).

    On the CPU, `CPU_OPTIONS` where this XLA accepts them. They change how XLA generates code,
    not what it computes beyond rounding. Only programs built with `jit` (and the fitter's own
    compiles) use them; importing diffphong sets no XLA flag of the process.
    """
    options = _options_for(jax.default_backend())
    return dict(options) if options else None


def jit(fun=None, *, filter: bool = False, **kwargs):
    """`jax.jit(fun, **kwargs)` (or `equinox.filter_jit` with `filter=True`) with `compiler_options()`.

    Usable as `@jit` or `@jit(static_argnums=0)`. The jitted function is made on first use,
    so that decorating at import time starts no backend; inside another trace it is inlined
    as any jit.
    """
    if fun is None:
        return functools.partial(jit, filter=filter, **kwargs)
    return _Jit(fun, filter, kwargs)


class _Jit:
    def __init__(self, fun, filter: bool, kwargs: dict):
        self._fun, self._filter, self._kwargs, self._jitted = fun, filter, kwargs, {}
        functools.update_wrapper(self, fun)

    def _get(self, top_level: bool = True):
        # JAX takes compiler options only on a top-level jit: called inside another trace (its
        # arguments are tracers) this is a plain jit, compiled with the outer program's options.
        if top_level not in self._jitted:
            options = dict(compiler_options=compiler_options()) if top_level else {}
            if self._filter:
                import equinox as eqx

                self._jitted[top_level] = eqx.filter_jit(self._fun, **options, **self._kwargs)
            else:
                self._jitted[top_level] = jax.jit(self._fun, **options, **self._kwargs)
        return self._jitted[top_level]

    def __call__(self, *args, **kwargs):
        nested = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs)))
        return self._get(not nested)(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._get().lower(*args, **kwargs)


@lru_cache(maxsize=None)
def _source_hash(package_dir: str) -> str:
    digest = hashlib.sha256()
    for path in sorted(pathlib.Path(package_dir).rglob("*.py")):
        digest.update(path.relative_to(package_dir).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _package_dir(module_name: str) -> str:
    top = sys.modules[module_name.split(".")[0]]
    return str(pathlib.Path(top.__file__).resolve().parent)


@lru_cache(maxsize=None)
def _versions() -> tuple:
    # From the installed metadata, not the modules: optimistix is imported only when a solve is traced.
    from importlib import metadata

    out = []
    for name in _VERSIONED:
        try:
            out.append(metadata.version(name))
        except metadata.PackageNotFoundError:
            out.append(None)
    return tuple(out)


def fingerprint(*module_names: str) -> str:
    """A hash of the sources of `diffphong`, the packages of `module_names` and the versions of JAX and friends."""
    versions = _versions()
    dirs = sorted({_package_dir(__name__), *(_package_dir(m) for m in module_names)})
    return hashlib.sha256(repr((FORMAT, versions, [_source_hash(d) for d in dirs])).encode()).hexdigest()


def _function_module(fun) -> str:
    while hasattr(fun, "func"):  # functools.partial
        fun = fun.func
    return getattr(fun, "__module__", None) or __name__


def _key(name: str, fun, static, in_tree, leaves) -> str:
    avals = [(np.shape(x), str(jax.numpy.result_type(x)), bool(getattr(x, "weak_type", False))) for x in leaves]
    x64 = jax.dtypes.canonicalize_dtype(np.float64) == np.float64  # the effective mode, inside enable_x64 too
    parts = (name, repr(static), str(in_tree), avals, x64, jax.default_backend(), fingerprint(_function_module(fun)))
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:32]


def _write_atomic(path: pathlib.Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _export(fun, in_tree, leaves):
    """`(exported, out_tree)` of `fun` on the flat leaves."""
    import jax.export

    out_tree = []

    def flat(*xs):
        out = fun(*jax.tree.unflatten(in_tree, xs))
        values, tree = jax.tree.flatten(out)
        out_tree.append(tree)
        return values

    avals = [jax.ShapeDtypeStruct(np.shape(x), jax.numpy.result_type(x)) for x in leaves]
    # diffphong's own FFI kernel (the z-buffer) may be in a program: JAX exports only the custom
    # calls it vouches for, so this one is allowed by name, and registered before a later
    # process runs the program (`_uses_zbuffer`).
    checks = [jax.export.DisabledSafetyCheck.custom_call(_compiled.TARGET)]
    return jax.export.export(jax.jit(flat), disabled_checks=checks)(*avals), out_tree[0]


def _uses_zbuffer(exp) -> bool:
    return _compiled.TARGET in exp.mlir_module()


def _load(path: pathlib.Path):
    """`(exported, out_tree)` from a stored file; registers the z-buffer kernel if the program calls it."""
    import jax.export

    with open(path, "rb") as f:
        skeleton, blob, zbuffer = pickle.load(f)
    if zbuffer:
        _compiled._register()
    return jax.export.deserialize(bytearray(blob)), jax.tree.structure(skeleton)


def exported(name: str, fun, args: tuple, *, static=None):
    """`fun`, or inside `program_cache` a `jax.jit` function backed by a stored exported program.

    **Arguments:**

    - `name`: a label for the stored file.
    - `fun`: a function of `*args` (static options bound, e.g. with `functools.partial`).
    - `args`: example arguments (pytrees of arrays); the program is for their shapes and dtypes.
    - `static`: every option bound into `fun` that changes the program (its `repr` is keyed).

    **Returns:** a function of `*args`: `fun` itself outside `program_cache` (so the caller's own
    jit caches work as before), else a `jax.jit` function.
    """
    folder = program_dir()
    if folder is None:
        return fun
    leaves, in_tree = jax.tree.flatten(args)
    key = _key(name, fun, static, in_tree, leaves)
    if key in _LOADED:
        return _LOADED[key]
    path = folder / "diffphong-programs" / f"{name}-{key}.bin"
    unexportable = path.with_suffix(".unexportable")
    if unexportable.exists():
        _LOADED[key] = jit(fun)
        return _LOADED[key]
    try:
        exp, out_tree = _load(path)
    except Exception:  # noqa: BLE001 - absent, truncated, or from another build: export it again
        try:
            exp, out_tree = _export(fun, in_tree, leaves)
            blob = bytes(exp.serialize())
        except ImportError:  # serialisation needs the flatbuffers package: trace as usual, mark nothing
            _LOADED[key] = jit(fun)
            return _LOADED[key]
        except Exception:  # noqa: BLE001 - not exportable (a host callback, a custom call): trace as usual
            with contextlib.suppress(OSError):
                _write_atomic(unexportable, b"")
            _LOADED[key] = jit(fun)
            return _LOADED[key]
        with contextlib.suppress(OSError):  # a read-only cache costs speed, never the result
            # The output's structure as a value with int leaves: a pickled PyTreeDef of equinox
            # Modules does not survive unpickling, a pickled Module does.
            skeleton = jax.tree.unflatten(out_tree, list(range(out_tree.num_leaves)))
            _write_atomic(path, pickle.dumps((skeleton, blob, _uses_zbuffer(exp))))

    def run(*xs):
        return jax.tree.unflatten(out_tree, exp.call(*jax.tree.leaves(xs)))

    _LOADED[key] = jit(run)
    return _LOADED[key]
