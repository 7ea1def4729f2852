"""JAX's persistent compilation cache, turned on by `enable_compilation_cache()` (never on import).

A fit or render compiles in about a second; the cache makes the next process's first call load
the compiled code instead. The command line calls `enable_compilation_cache()`; library users
call it themselves if they want it.

What the folder holds runs as the user (JAX's entries are native code), so it is used only where
no one else can write to it (`private_folder`): a cache shared between users is not supported.
"""

import os
import pathlib
import stat
import warnings

# JAX writes an entry in place unless its eviction is on: then every read and write holds a
# file lock, so a process never reads an entry another is still writing (two first fits started
# at once on an empty cache). A bound this size evicts nothing in ordinary use.
MAX_SIZE = 2 << 30
_WARNED: set = set()


def cache_dir() -> pathlib.Path:
    """`$DIFFPHONG_CACHE_DIR`, else `$XDG_CACHE_HOME/diffphong/jax` (i.e. `~/.cache/diffphong/jax`)."""
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(os.environ.get("DIFFPHONG_CACHE_DIR") or pathlib.Path(base) / "diffphong" / "jax")


def private_folder(folder: str | os.PathLike) -> pathlib.Path | None:
    """`folder` (created with mode 0700 where absent) if this user owns it and neither group nor
    others may write to it; else `None`, with one warning a process saying why."""
    folder = pathlib.Path(folder)
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        info = folder.stat()
    except OSError as e:
        reason = f"it cannot be created ({e.strerror})"
    else:
        if not stat.S_ISDIR(info.st_mode):
            reason = "it is not a folder"
        elif info.st_uid != os.getuid():
            reason = f"it belongs to another user (uid {info.st_uid})"
        elif info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            reason = f"group or others may write to it (mode {stat.S_IMODE(info.st_mode):o})"
        else:
            return folder
    if folder not in _WARNED:
        _WARNED.add(folder)
        warnings.warn(f"diffphong: the cache in {folder} is off for this process: {reason}; whoever can write "
                      "there runs code as you. Give each user a folder of their own (chmod 700).", stacklevel=3)
    return None


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache for this process.

    It changes three `jax.config` values: `jax_compilation_cache_dir` (to `path/xla`),
    `jax_persistent_cache_min_compile_time_secs` (to 0, so that every compilation is cached:
    diffphong's are short but many) and `jax_compilation_cache_max_size` (to `MAX_SIZE`, 2 GiB,
    unless set: JAX locks its entries only when its eviction is on, and then no process reads
    an entry half-written by another). A cache folder already configured in JAX is kept, and
    `DIFFPHONG_COMPILATION_CACHE=0` in the environment turns the call into a no-op.

    The folder is used only if this user owns it and neither group nor others may write to it
    (it is created with mode 0700); otherwise the cache stays off, with a warning.

    **Arguments:**

    - `path`: the cache folder; default `cache_dir()`.

    **Returns:** the folder in use (stored programs go there too: `diffphong.program_cache`),
    or `None` where the cache stays off (disabled, not private, or the folder cannot be created,
    e.g. a read-only home).
    """
    import jax

    if os.environ.get("DIFFPHONG_COMPILATION_CACHE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    if jax.config.jax_compilation_cache_dir:
        return private_folder(jax.config.jax_compilation_cache_dir)
    folder = private_folder(pathlib.Path(path) if path is not None else cache_dir())
    entries = None if folder is None else private_folder(folder / "xla")
    if entries is None:
        return None
    jax.config.update("jax_compilation_cache_dir", str(entries))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if jax.config.jax_compilation_cache_max_size == -1:
        jax.config.update("jax_compilation_cache_max_size", MAX_SIZE)
    return folder
