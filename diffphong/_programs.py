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

A stored file holds data only, never code to run on loading: a line of JSON (the key, whether the
program calls the z-buffer, and the output's tree: tuples, lists, dicts, `None` and equinox Modules
of diffphong, fitting and the libraries they use, named by class, with their static fields as JSON
values), then the bytes of `jax.export.Exported.serialize()`. The folder is used only where no one
else may write to it (`diffphong._cache.private_folder`), and a file that does not load is
reported (a warning) and replaced.
"""

import contextlib
import contextvars
import dataclasses
import functools
import hashlib
import importlib
import json
import os
import pathlib
import sys
import tempfile
import warnings
from functools import lru_cache

import jax
import numpy as np

from . import _budget, _cache, _compiled

_FOLDER: contextvars.ContextVar = contextvars.ContextVar("diffphong_program_cache", default=None)
_LOADED: dict = {}  # key -> jitted program, per process; emptied when programs are released
_LOADED_MAX = 256
_VERSIONED = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy")
FORMAT = 3  # bump when the stored layout changes
_MAGIC = b"diffphong-program\n"
# The packages whose Module classes a stored tree may name (imported by name on loading).
_TRUSTED = ("diffphong", "fitting", "equinox", "optimistix", "lineax")
_budget.on_release(lambda: _LOADED.clear())

# XLA's CPU fusion emitters (jaxlib 0.10's default) compile the fitter's programs 1.3-1.7x slower
# than its older loop emitters, and run them no faster: from as fast to 1.3x slower in our runs
# (`python -m benchmarks.compiler_options`; docs/fit-goals.md has one). So diffphong's fitting
# programs are compiled with the loop emitters; see `compiler_options`. And in one piece: XLA splits
# a module's code into parts it generates in parallel, each of which takes memory mappings of its
# own: a fit's programs held 154 mappings each split (the default), 85 in one piece, compiled as
# fast on 2 cores (`diffphong._budget`: the mappings are what bound a long process).
CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_cpu_parallel_codegen_split_count": 1}


def program_dir() -> pathlib.Path | None:
    """The folder of stored programs (and parsed meshes), or `None` outside `program_cache`."""
    return _FOLDER.get()


@contextlib.contextmanager
def program_cache(folder: str | os.PathLike | None):
    """Within this block, keep traced programs and parsed meshes in `folder` (`None`: keep none).

    The folder is used only if this user owns it and neither group nor others may write to it
    (created with mode 0700 where absent); otherwise nothing is kept, with one warning.
    """
    if folder is not None:
        folder = _cache.private_folder(folder)
        for sub in ("diffphong-programs", "diffphong-meshes"):
            if folder is not None and _cache.private_folder(folder / sub) is None:
                folder = None
    token = _FOLDER.set(folder)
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
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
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
    # diffphong's own FFI kernels (the z-buffer, the shadow rays) may be in a program: JAX exports only
    # the custom calls it vouches for, so these are allowed by name, and registered before a later
    # process runs the program (`_uses_zbuffer`).
    checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in _KERNELS]
    return jax.export.export(jax.jit(flat), disabled_checks=checks)(*avals), out_tree[0]


_KERNELS = (_compiled.TARGET, _compiled.CANVAS_TARGET, "diffphong_visibility")  # `_visibility.VISIBILITY_TARGET`


def _uses_zbuffer(exp) -> bool:
    """Whether the program calls one of diffphong's kernels (all are registered before it runs)."""
    module = exp.mlir_module()
    return any(t in module for t in _KERNELS)


class _NotData(Exception):
    """A tree that the stored format cannot describe (or a description that names no such tree)."""


_LEAF = object()  # a leaf's place in a skeleton (the tree with placeholder leaves)


def _static_value(v):
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, tuple):
        return {"tuple": [_static_value(x) for x in v]}
    raise _NotData(f"a static field of type {type(v).__name__}")


def _describe(x):
    """The JSON description of a skeleton (see `_LEAF`)."""
    import equinox as eqx

    if x is _LEAF:
        return "*"
    if x is None:
        return None
    if type(x) in (tuple, list):
        return {type(x).__name__: [_describe(c) for c in x]}
    if type(x) is dict and all(isinstance(k, str) for k in x):
        return {"dict": [[k, _describe(x[k])] for k in sorted(x)]}
    if isinstance(x, eqx.Module):
        cls, fields = type(x), dataclasses.fields(x)
        if set(x.__dict__) != {f.name for f in fields} or "<locals>" in cls.__qualname__:
            raise _NotData(f"a {cls.__qualname__} with fields of its own")
        return {"module": f"{cls.__module__}:{cls.__qualname__}",
                "fields": {f.name: _describe(x.__dict__[f.name]) for f in fields if not f.metadata.get("static")},
                "static": {f.name: _static_value(x.__dict__[f.name]) for f in fields if f.metadata.get("static")}}
    raise _NotData(f"a node of type {type(x).__name__}")


def _static_from(v):
    if isinstance(v, dict):
        if set(v) != {"tuple"} or not isinstance(v["tuple"], list):
            raise _NotData("a static value that is not JSON data")
        return tuple(_static_from(x) for x in v["tuple"])
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    raise _NotData("a static value that is not JSON data")


def _module_class(name):
    """The equinox Module class `module:qualname`, imported from one of `_TRUSTED` only."""
    import equinox as eqx

    module, _, qualname = str(name).partition(":")
    if module.split(".")[0] not in _TRUSTED or not qualname:
        raise _NotData(f"a class outside {', '.join(_TRUSTED)}: {name!r}")
    obj = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and issubclass(obj, eqx.Module)):
        raise _NotData(f"{name!r} is not an equinox Module")
    return obj


def _skeleton(d):
    """The skeleton a `_describe` description describes (Modules made as equinox unflattens them)."""
    if d == "*":
        return _LEAF
    if d is None:
        return None
    if not isinstance(d, dict) or len(d) not in (1, 3):
        raise _NotData("not a tree description")
    if "tuple" in d or "list" in d:
        kind = tuple if "tuple" in d else list
        return kind(_skeleton(c) for c in d[kind.__name__])
    if "dict" in d:
        return {str(k): _skeleton(v) for k, v in d["dict"]}
    cls = _module_class(d["module"])
    fields = {f.name: bool(f.metadata.get("static")) for f in dataclasses.fields(cls)}
    dynamic, static = dict(d["fields"]), dict(d["static"])
    if {k for k, s in fields.items() if not s} != set(dynamic) or {k for k, s in fields.items() if s} != set(static):
        raise _NotData(f"the fields of {d['module']} have changed")
    obj = object.__new__(cls)
    for k, v in dynamic.items():
        object.__setattr__(obj, k, _skeleton(v))
    for k, v in static.items():
        object.__setattr__(obj, k, _static_from(v))
    return obj


def _encode(key: str, exp, out_tree) -> bytes:
    """A stored file: `_MAGIC`, one line of JSON, then the serialised program."""
    skeleton = jax.tree.unflatten(out_tree, [_LEAF] * out_tree.num_leaves)
    header = dict(format=FORMAT, key=key, zbuffer=_uses_zbuffer(exp), out=_describe(skeleton), out_tree=str(out_tree))
    return _MAGIC + json.dumps(header, separators=(",", ":")).encode() + b"\n" + bytes(exp.serialize())


def _load(path: pathlib.Path, key: str):
    """`(exported, out_tree)` from a stored file; registers the z-buffer kernel if the program calls it.

    Raises `FileNotFoundError` where there is none, another exception where it does not load.
    """
    import jax.export

    data = path.read_bytes()
    if not data.startswith(_MAGIC):
        raise _NotData("not a stored program of this format")
    line, _, blob = data[len(_MAGIC):].partition(b"\n")
    header = json.loads(line)
    if not isinstance(header, dict) or header.get("format") != FORMAT or header.get("key") != key:
        raise _NotData("a stored program of another format or key")
    out_tree = jax.tree.structure(_skeleton(header["out"]))
    if str(out_tree) != header.get("out_tree"):
        raise _NotData("its tree description does not give its tree")
    if header.get("zbuffer"):
        from . import _visibility

        _compiled._register()
        _visibility._register()
    return jax.export.deserialize(bytearray(blob)), out_tree


def _remember(key: str, program):
    _LOADED[key] = program
    while len(_LOADED) > _LOADED_MAX:
        _LOADED.pop(next(iter(_LOADED)))
    return program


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
        return _remember(key, jit(fun))
    try:
        exp, out_tree = _load(path, key)
    except FileNotFoundError:
        exp = None
    except Exception as e:  # noqa: BLE001 - truncated, planted, or from another build: say so, replace it
        warnings.warn(f"diffphong: the stored program {path} did not load ({type(e).__name__}: {e}); "
                      "it is traced again and replaced", stacklevel=2)
        exp = None
    if exp is None:
        try:
            exp, out_tree = _export(fun, in_tree, leaves)
            data = _encode(key, exp, out_tree)
        except ImportError:  # serialisation needs the flatbuffers package: trace as usual, mark nothing
            return _remember(key, jit(fun))
        except _NotData:  # an output tree the format cannot describe: trace as usual each process
            return _remember(key, jit(fun))
        except Exception:  # noqa: BLE001 - not exportable (a host callback, a custom call): trace as usual
            with contextlib.suppress(OSError):
                _write_atomic(unexportable, b"")
            return _remember(key, jit(fun))
        with contextlib.suppress(OSError):  # a read-only cache costs speed, never the result
            _write_atomic(path, data)

    def run(*xs):
        return jax.tree.unflatten(out_tree, exp.call(*jax.tree.leaves(xs)))

    return _remember(key, jit(run))
