"""Progress of a long fit on a terminal: one line on stderr with the time so far, cleared at the end.

A fit is one compiled program (and `model="auto"` a few), so there is no step count to show
without a host callback in the solve (which would slow it and keep it from being stored as a
program); the line says that the fit is running, which candidate model selection is fitting
(`stage`) and for how long. It appears only after `delay` seconds and only when the stream is a
terminal, so short fits, pipes and logs see nothing.

The library itself never prints: code that knows what it is doing (`fitting._select`) calls
`stage(text)`, which reaches the progress line of the enclosing `progress` block through a
context variable, and does nothing where no such block is open (a library call, a worker thread).
"""

import contextlib
import contextvars
import sys
import threading
import time
from collections.abc import Callable

DELAY = 1.0  # seconds before the line appears
INTERVAL = 0.25

_STAGE: contextvars.ContextVar[Callable[[str], None] | None] = contextvars.ContextVar("diffphong_stage", default=None)


def stage(text: str) -> None:
    """Name what the enclosing `progress` block is doing now (e.g. `"gray (2 of 4)"`); a no-op outside one."""
    report = _STAGE.get()
    if report is not None:
        report(text)


@contextlib.contextmanager
def reporting(report: Callable[[str], None]):
    """Send `stage` texts to `report` while the block runs (what `progress` does with its line)."""
    token = _STAGE.set(report)
    try:
        yield
    finally:
        _STAGE.reset(token)


@contextlib.contextmanager
def progress(label: str, *, enabled: bool = True, stream=None, delay: float | None = None):
    """Show `label`, the latest `stage` and the elapsed time on `stream` (default stderr) while the block runs."""
    stream = sys.stderr if stream is None else stream
    if not enabled or not _is_terminal(stream):
        yield
        return
    delay = DELAY if delay is None else delay
    done = threading.Event()
    start = time.perf_counter()
    shown = [0]
    now = [""]  # the latest stage, set from the fitting thread

    def show():
        if done.wait(delay):
            return
        while not done.is_set():
            text = f"{label}{' ' + now[0] if now[0] else ''} ... {time.perf_counter() - start:.1f} s"
            stream.write("\r" + text.ljust(shown[0]))  # pad over a longer line before it
            stream.flush()
            shown[0] = max(shown[0], len(text))
            done.wait(INTERVAL)

    thread = threading.Thread(target=show, daemon=True)
    thread.start()
    try:
        with reporting(lambda text: now.__setitem__(0, text)):
            yield
    finally:
        done.set()
        thread.join()
        if shown[0]:
            stream.write("\r" + " " * shown[0] + "\r")  # leave the terminal as it was
            stream.flush()


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
