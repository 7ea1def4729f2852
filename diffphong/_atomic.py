"""Atomic file output: write to a hidden temporary beside the target, then rename over it."""

import contextlib
import os
import pathlib
import secrets
from collections.abc import Iterable, Iterator

from ._errors import DiffPhongError


def _fsync_path(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder: pathlib.Path) -> None:
    # Makes the rename itself durable; folders cannot be opened this way on Windows.
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, suffix: str | None = None) -> Iterator[pathlib.Path]:
    """Yield a temporary path to write to; on success it replaces `path` in one rename.

    The temporary lies in the same folder as `path` (so the rename never crosses file systems) and is
    named `.STEM.tmp-<random>SUFFIX`, hidden, with the real extension last so that libraries which
    pick a format by extension write the right one. It is created empty (mode 0o666 less the umask)
    to reserve the name; the caller overwrites it.

    On normal exit the file is fsynced, `os.replace`d over `path` and the folder is fsynced. On an
    exception the temporary is removed and the exception re-raised: a file already at `path` is left
    untouched.

    **Arguments:**
    - `path`: the file to create or replace.
    - `suffix`: the temporary's extension; defaults to `path`'s own (e.g. `".png"`).

    **Raises:** `DiffPhongError` if the folder of `path` does not exist.
    """
    path = pathlib.Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise DiffPhongError(f"cannot write {path}: folder {folder} does not exist")
    ext = path.suffix if suffix is None else suffix
    while True:
        tmp = folder / f".{path.stem}.tmp-{secrets.token_hex(4)}{ext}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            break
        except FileExistsError:
            continue
    try:
        yield tmp
        _fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_folder(folder)


def write_text_atomic(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Write `text` (UTF-8) to `path` through `atomic_write`; return `path` as a `Path`."""
    path = pathlib.Path(path)
    with atomic_write(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


def check_writable_output(
    path: str | os.PathLike, *, force: bool, inputs: Iterable[str | os.PathLike] = ()
) -> pathlib.Path:
    """Check that `path` may be written before any work is done; return it as a `Path`.

    **Raises:** `DiffPhongError` if `path` is one of `inputs` (compared after resolving links and
    relative parts), if it exists and `force` is false, if it is a folder, or if its parent folder
    does not exist.
    """
    path = pathlib.Path(path)
    resolved = path.resolve()
    for inp in inputs:
        if pathlib.Path(inp).resolve() == resolved:
            raise DiffPhongError(f"refusing to overwrite input {inp} with output {path}")
    if path.is_dir():
        raise DiffPhongError(f"output {path} is a folder, not a file")
    if path.exists() and not force:
        raise DiffPhongError(f"output {path} exists; pass --force to overwrite")
    if not path.parent.is_dir():
        raise DiffPhongError(f"cannot write {path}: folder {path.parent} does not exist")
    return path
