"""Progress of a long fit on a terminal: one line on stderr with the time so far, cleared at the end.

A fit is one compiled program (and `model="auto"` a few), so there is no step count to show
without a host callback in the solve (which would slow it and keep it from being stored as a
program); the line says that the fit is running and for how long. It appears only after
`delay` seconds and only when the stream is a terminal, so short fits, pipes and logs see
nothing.
"""

import contextlib
import sys
import threading
import time

DELAY = 1.0  # seconds before the line appears
INTERVAL = 0.25


@contextlib.contextmanager
def progress(label: str, *, enabled: bool = True, stream=None, delay: float | None = None):
    """Show `label` and the elapsed time on `stream` (default stderr) while the block runs."""
    stream = sys.stderr if stream is None else stream
    if not enabled or not _is_terminal(stream):
        yield
        return
    delay = DELAY if delay is None else delay
    done = threading.Event()
    start = time.perf_counter()
    shown = []

    def show():
        if done.wait(delay):
            return
        while not done.is_set():
            text = f"\r{label} ... {time.perf_counter() - start:.1f} s"
            stream.write(text)
            stream.flush()
            shown.append(len(text))
            done.wait(INTERVAL)

    thread = threading.Thread(target=show, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        if shown:
            stream.write("\r" + " " * max(shown) + "\r")  # leave the terminal as it was
            stream.flush()


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
