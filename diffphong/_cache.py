"""JAX's persistent compilation cache, on by default in a user cache folder.

A fit or render compiles in about a second; the cache makes the next process's first call
load the compiled code instead. Set `DIFFPHONG_COMPILATION_CACHE=0` to leave JAX's cache
alone, or `DIFFPHONG_CACHE_DIR` to put it elsewhere (default
`$XDG_CACHE_HOME/diffphong/jax`, i.e. `~/.cache/diffphong/jax`). A cache folder the user
already configured in JAX is never replaced.
"""

import os
import pathlib

import jax


def cache_dir() -> pathlib.Path:
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(os.environ.get("DIFFPHONG_CACHE_DIR") or pathlib.Path(base) / "diffphong" / "jax")


def enable_compilation_cache() -> pathlib.Path | None:
    """Point JAX's persistent cache at `cache_dir()` unless disabled or already configured."""
    if os.environ.get("DIFFPHONG_COMPILATION_CACHE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    if jax.config.jax_compilation_cache_dir:
        return pathlib.Path(jax.config.jax_compilation_cache_dir)
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return path
