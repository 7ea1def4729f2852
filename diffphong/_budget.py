"""A bounded set of compiled programs: `set_program_budget(n)` caps the executables a process keeps.

Every XLA:CPU executable holds about 107-146 memory mappings (its LLVM code and data sections;
146 measured here for the fitter's programs) for as long as something caches it, and JAX's own
caches keep one per shape ever seen. Linux's default `vm.max_map_count` is 65,530, so a study that
compiles a few hundred programs in one process dies inside XLA ("Cannot allocate memory", then a
segfault). Here, every executable JAX creates (compiled, or loaded from the persistent cache) is
counted with a `jax.monitoring` listener; when a call of diffphong or fitting ends (or starts)
with more than the budget created since the last release, JAX's caches (`jax.clear_caches()`)
and the project's are released together. Repeated calls of known shapes compile nothing, so they
never move the count: the warm path stays warm.

The default, 256, keeps the released set at 256 x 85-146 = 22-37k mappings (85 a program measured
over a soak of varied fits, `python -m benchmarks soak`; 146 for the largest of the fitter's
programs), under 60% of 65,530 with room for the programs of the call in progress (4-5 for a
one-model fit, a few dozen for an auto ladder) and the libraries' own (~500); their code and
buffers cost ~6 MB of memory each, so ~1.5 GB at most. Since a fit's programs are compiled per
size class (`fitting._tiles`), a study's working set is bounded by its options, not its image
sizes: the soak's (2 meshes, 1-2 lights, 2 shadings, 2 specular forms, 4 models, 2 solvers, images
to 256²) holds ~270 programs. The budget must be larger than one call's programs, else every call
releases what it compiled and the next call of the same shape compiles again; a study whose
working set passes it compiles again what it released (raise it with `set_program_budget`).
"""

import collections
import contextlib
import functools
import threading
import time

import jax

DEFAULT_BUDGET = 256
_WAIT_SECONDS = 10.0
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # one per executable made, cache hits too
# Tracing, lowering and XLA's compile: the phases of making a program, whose wall time a call reports.
_PHASES = (_COMPILE_EVENT, "/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration")
_INTERVALS: collections.deque = collections.deque(maxlen=1 << 16)  # (start, end) of each phase, perf_counter seconds

_state = dict(budget=DEFAULT_BUDGET, created=0, listening=False, in_flight=0, pending=False)
_lock = threading.Condition()
_depth = threading.local()
_RELEASERS: list = []  # the project's caches of programs, each a function that empties one


def set_program_budget(n: int) -> None:
    """Keep at most about `n` compiled programs alive in this process (default 256).

    When a call of `render`, `fitting.fit` or one fit of `fitting.fit_many` starts or ends with
    more than `n` executables created since the last release, every cached program is released
    (`jax.clear_caches()` and diffphong's and fitting's own caches): the next calls compile
    again what they use. `n` must exceed the programs of one call (a fit of one model: 4-5).

    **Arguments:**

    - `n`: a positive int.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        from ._errors import OptionError

        raise OptionError(f"program budget must be a positive int; got {n!r}")
    _listen()
    with _lock:
        _state["budget"] = n


def program_budget() -> int:
    """The budget `set_program_budget` set (default 256)."""
    return _state["budget"]


def programs_created() -> int:
    """The executables JAX created in this process since the last release (counted once a
    diffphong call or `set_program_budget` has run)."""
    return _state["created"]


def live_programs() -> int:
    """The compiled executables alive now on JAX's default backend (all of them, the user's too)."""
    import jax.extend

    return len(jax.extend.backend.get_backend().live_executables())


def on_release(releaser) -> None:
    """Call `releaser()` (it empties a cache of compiled programs) whenever programs are released."""
    _RELEASERS.append(releaser)


def release_programs() -> None:
    """Release every cached program now: JAX's caches and the project's."""
    with _lock:
        _release()


def _release() -> None:
    for releaser in _RELEASERS:
        releaser()
    jax.clear_caches()
    _state["created"], _state["pending"] = 0, False


def _count(event: str, duration: float, **kwargs) -> None:
    if event == _COMPILE_EVENT:
        _state["created"] += 1  # under the GIL; an off-by-one race costs nothing here
    if event in _PHASES:
        now = time.perf_counter()
        _INTERVALS.append((now - duration, now))


def compile_wall_seconds(since: float, until: float) -> float:
    """The wall time within `[since, until]` (`time.perf_counter()` seconds) during which JAX was
    tracing, lowering or compiling a program in any thread (overlapping phases counted once).

    JAX reports each phase's duration as it ends (`jax.monitoring`); phases nest (a program
    traced inside another's trace) and overlap (a compile in another thread), so the union of
    their intervals is taken. Counted once a diffphong call or `set_program_budget` has run.
    """
    spans = sorted((max(a, since), min(b, until)) for a, b in list(_INTERVALS) if b > since and a < until)
    total, end = 0.0, since
    for a, b in spans:
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def _listen() -> None:
    with _lock:
        if not _state["listening"]:
            jax.monitoring.register_event_duration_secs_listener(_count)
            _state["listening"] = True


def _over() -> bool:
    return _state["created"] > _state["budget"]


@contextlib.contextmanager
def bounded_programs():
    """Within this block, a call of the project: programs are released at its start or end when
    more than the budget were created. Only the outermost block of a thread releases, and only
    while no other thread is inside one (a release then waits for them, and holds new ones back)."""
    depth = getattr(_depth, "n", 0)
    if depth:
        _depth.n = depth + 1
        try:
            yield
        finally:
            _depth.n = depth
        return
    _listen()
    with _lock:
        # Wait (a while: never for a thread that waits on this one) for the others to finish.
        _lock.wait_for(lambda: not (_state["pending"] and _state["in_flight"]), timeout=_WAIT_SECONDS)
        if not _state["in_flight"] and (_over() or _state["pending"]):
            _release()
        _state["in_flight"] += 1
    _depth.n = 1
    try:
        yield
    finally:
        _depth.n = 0
        with _lock:
            _state["in_flight"] -= 1
            if _over() or _state["pending"]:
                if _state["in_flight"]:
                    _state["pending"] = True
                else:
                    _release()
            _lock.notify_all()


def bounded(fun):
    """`fun` run inside `bounded_programs()`, except when called inside a trace (tracer arguments)."""

    @functools.wraps(fun)
    def wrapper(*args, **kwargs):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs))):
            return fun(*args, **kwargs)
        with bounded_programs():
            return fun(*args, **kwargs)

    return wrapper
