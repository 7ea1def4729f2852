"""JAX's persistent compilation cache, turned on by `enable_compilation_cache()` (never on import).

A fit or render compiles in about a second; the cache makes the next process's first call load
the compiled code instead. The command line calls `enable_compilation_cache()`; library users
call it themselves if they want it.
"""

import os
import pathlib


def cache_dir() -> pathlib.Path:
    """`$DIFFPHONG_CACHE_DIR`, else `$XDG_CACHE_HOME/diffphong/jax` (i.e. `~/.cache/diffphong/jax`)."""
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(os.environ.get("DIFFPHONG_CACHE_DIR") or pathlib.Path(base) / "diffphong" / "jax")


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache for this process.

    It changes two `jax.config` values: `jax_compilation_cache_dir` (to `path`) and
    `jax_persistent_cache_min_compile_time_secs` (to 0, so that every compilation is cached:
    diffphong's are short but many). A cache folder already configured in JAX is kept, and
    `DIFFPHONG_COMPILATION_CACHE=0` in the environment turns the call into a no-op.

    **Arguments:**

    - `path`: the cache folder; default `cache_dir()`.

    **Returns:** the folder in use, or `None` where the cache stays off (disabled, or the
    folder cannot be created, e.g. a read-only home).
    """
    import jax

    if os.environ.get("DIFFPHONG_COMPILATION_CACHE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    if jax.config.jax_compilation_cache_dir:
        return pathlib.Path(jax.config.jax_compilation_cache_dir)
    folder = pathlib.Path(path) if path is not None else cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return folder
