"""Batched fits in one process: many `fit` calls whose compiled solves run together, one per batch.

`run_batched(calls)` runs each call (a `fit` of one problem) by *replay*: a call runs until it
reaches a batchable program (the start grid, the solve), which records its arguments and stops
the call (`Pending`). When every call has stopped or finished, the recorded calls that share a
program and argument shapes run as one vmapped program (`jax.vmap`, or `lax.map` in chunks),
and every stopped call is run again from the start: calls already answered return their
recorded results, in order, until the next one stops it or the fit finishes. `build_problem` is
recorded too, so a replay does not redo it; the rasterization and terms of one scene object are
computed once for all calls (`shared`).

So each problem goes through exactly the code of `fit` (validation, defaults, model selection,
multi-start, diagnostics), keeps its own convergence (a vmapped `while_loop` freezes a problem's
state once its own condition is false) and fails alone: a bad problem raises `FitError` before
any batch, a diverging one carries its own result code.
"""

import contextlib
import contextvars
import time
from dataclasses import dataclass, field, replace

import jax
import numpy as np

from diffphong import DEFAULT_PROGRAM_BUDGET, compiler_options, on_release

_STATE: contextvars.ContextVar = contextvars.ContextVar("fitting_batch", default=None)
MODES = ("serial", "vmap", "map")


class Pending(Exception):
    """A batchable program was reached: its arguments are recorded, the fit resumes once the batch ran."""


@dataclass
class _Replay:
    records: list = field(default_factory=list)  # (signature, result) of each recorded call, in order
    position: int = 0
    request: tuple | None = None  # (signature, fun, args, x64) of the call waiting for its batch
    seconds: float = 0.0  # this call's share of the batches' run time
    shared: dict | None = None  # per-scene results, shared by the calls of one run_batched
    defer: bool = True  # False ("serial"): programs run at once, one fit after another

    def next_record(self, signature):
        if self.position < len(self.records):
            recorded, result = self.records[self.position]
            if recorded != signature:  # replay must be deterministic; anything else is a bug
                raise RuntimeError(f"fit_many replay diverged: expected {recorded[0]}, got {signature[0]}")
            self.position += 1
            return True, result
        return False, None


def active() -> bool:
    """Whether batchable programs are deferred to a batch here (not in "serial" mode)."""
    state = _STATE.get()
    return state is not None and state.defer


def recorded(signature, compute):
    """`compute()`, run once per call: a replay returns the recorded result."""
    state = _STATE.get()
    if state is None:
        return compute()
    found, result = state.next_record(signature)
    if found:
        return result
    result = compute()
    state.records.append((signature, result))
    state.position += 1
    return result


def shared(key, compute):
    """`compute()` once for all calls of this `run_batched` (results that depend only on a scene)."""
    state = _STATE.get()
    if state is None or state.shared is None:
        return compute()
    if key not in state.shared:
        state.shared[key] = compute()
    return state.shared[key]


@contextlib.contextmanager
def sharing():
    """Outside `run_batched`, share `shared` results (a scene's rasterization and terms) within the block."""
    if _STATE.get() is not None:  # inside run_batched: already shared
        yield
        return
    token = _STATE.set(_Replay(shared={}, defer=False))
    try:
        yield
    finally:
        _STATE.reset(token)


def _avals(args) -> tuple:
    leaves, tree = jax.tree.flatten(args)
    return str(tree), tuple((np.shape(x), str(getattr(x, "dtype", None) or np.result_type(x))) for x in leaves)


def batched(name: str, static, fun, args: tuple):
    """`fun(*args)` with `fun` batchable: inside `run_batched`, recorded and run with the others."""
    state = _STATE.get()
    signature = (name, static, _avals(args))
    found, result = state.next_record(signature)
    if found:
        return result
    x64 = bool(jax.dtypes.canonicalize_dtype(np.float64) == np.float64)
    state.request = (signature, fun, args, x64)
    raise Pending


_PROGRAMS: dict = {}  # the batched programs, the oldest dropped past _PROGRAMS_MAX
_PROGRAMS_MAX = DEFAULT_PROGRAM_BUDGET  # as `fitting._fit._COMPILED`: the program budget bounds them first
on_release(lambda: _PROGRAMS.clear())  # with JAX's caches, when the program budget is passed


def _program(signature, fun, size: int, mode: str, chunk: int, x64: bool, shared: tuple, tree, batched, common):
    """The compiled batched program of `fun` over `size` problems, called as `(batched, common)`:
    `shared[i]` says whether leaf `i` of the arguments (`tree`) is one array for all (in
    `common`, unbatched), else stacked (in `batched`)."""
    key = (signature, size, mode, chunk, x64, shared)
    if key not in _PROGRAMS:
        def one(batched, common):
            it_b, it_c = iter(batched), iter(common)
            return fun(*jax.tree.unflatten(tree, [next(it_c) if s else next(it_b) for s in shared]))

        def many(batched, common):
            if mode == "vmap":
                return jax.vmap(one, in_axes=(0, None))(batched, common)
            return jax.lax.map(lambda b: one(b, common), batched, batch_size=chunk)

        with jax.enable_x64(x64):
            _PROGRAMS[key] = jax.jit(many, compiler_options=compiler_options()).lower(batched, common).compile()
        while len(_PROGRAMS) > _PROGRAMS_MAX:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
    return _PROGRAMS[key]


def _bucket(n: int) -> int:
    """Batch sizes are padded to powers of two so that batches of similar size share a compilation."""
    return 1 << max(n - 1, 0).bit_length()


def _run_group(requests: list, mode: str, chunk: int, max_batch: int):
    """Run the recorded calls of one program together. **Returns:** `(outputs, seconds)` per call.

    An argument that is one object in every call (a scene's terms, shared by its fits) is
    passed once, not stacked: no copy of it per problem, and one read of it for all.
    """
    signature, fun, _, x64 = requests[0]
    outs, seconds = [], []
    for start in range(0, len(requests), max_batch):
        group = [r[2] for r in requests[start : start + max_batch]]
        size = _bucket(len(group))
        flat = [jax.tree.flatten(args) for args in group]
        tree = flat[0][1]
        columns = list(zip(*(leaves for leaves, _ in flat)))  # per leaf, its value in every call
        shared = [len(group) > 1 and all(x is column[0] for x in column) for column in columns]
        shared = (False, *shared[1:]) if all(shared) else tuple(shared)  # a map needs one batched argument
        with jax.enable_x64(x64):
            # copies of a member pad the batch: their results are discarded
            batched = [jax.device_put(np.stack([np.asarray(x) for x in column] + [np.asarray(column[-1])] * (size - len(group))))
                       for column, s in zip(columns, shared) if not s]
            common = [column[0] for column, s in zip(columns, shared) if s]
            program = _program(signature, fun, size, mode, chunk, x64, shared, tree, batched, common)
            t = time.perf_counter()
            result = jax.tree.map(np.asarray, jax.block_until_ready(program(batched, common)))
            elapsed = time.perf_counter() - t
        for i in range(len(group)):
            outs.append(jax.tree.map(lambda x: x[i], result))
            seconds.append(elapsed / len(group))
    return outs, seconds


def run_batched(calls: list, *, mode: str = "vmap", chunk: int = 8, max_batch: int = 64) -> list:
    """Run `calls` (each a function of no arguments returning a `FitResult`) with their programs batched.

    **Arguments:**

    - `calls`: the fits; each must go through the same code on every run (no randomness
      outside a fixed seed).
    - `mode`: `"serial"` (the programs run one fit after another; only the per-scene work is
      shared), `"vmap"` (one batched program) or `"map"` (`lax.map` over chunks of `chunk`).
    - `max_batch`: at most this many problems per batched program.

    **Returns:** the calls' results in order; a call's exception other than `Pending` propagates.
    """
    n = len(calls)
    scenes: dict = {}
    states = [_Replay(shared=scenes, defer=mode != "serial") for _ in range(n)]
    results: list = [None] * n
    waiting = list(range(n))
    while waiting:
        groups: dict = {}
        for i in waiting:
            state = states[i]
            state.position, state.request = 0, None
            token = _STATE.set(state)
            try:
                results[i] = calls[i]()
            except Pending:
                groups.setdefault(state.request[0], []).append(i)
            finally:
                _STATE.reset(token)
        waiting = sorted(i for members in groups.values() for i in members)
        for members in groups.values():
            outs, seconds = _run_group([states[i].request for i in members], mode, chunk, max_batch)
            for i, out, s in zip(members, outs, seconds):
                states[i].records.append((states[i].request[0], out))
                states[i].seconds += s
    return [_with_time(r, s.seconds) for r, s in zip(results, states)]


def _with_time(result, seconds: float):
    """A result whose `run_seconds` includes its share of the batches it ran in."""
    if seconds and hasattr(result, "run_seconds"):
        return replace(result, run_seconds=result.run_seconds + seconds)
    return result
