"""`fit_many`: many independent fits (studies, bootstrap, parameter sweeps) sharing one compilation.

In one process (`executor=None`) the fits are batched (`fitting._batch`): each runs the code of
`fit`, but the start grids and solves of problems with inputs of the same shapes run as one
vmapped program (`batch="vmap"`; `"map"` runs `lax.map` over chunks of 8), with the arguments
that are one object for all (a scene's terms) passed once, and the rasterization and terms of one
scene object are computed once. The default, `batch="serial"`, shares only that per-scene work
and runs the fits' programs one after another; `batch="threads"` runs two `fit` calls at a time
in threads, so that one fit's host work (its problem and diagnostics, in NumPy) overlaps
another's compiled programs; `None` runs plain `fit` calls. On 2 cores at 128² the four modes
measured within the machine's noise of one another, 0.6-1.7x the throughput of one-by-one fits
across runs (benchmarks/fit_many_throughput.py, docs/fit-goals.md): a fit there is about 9 ms,
of which the batched programs would save at most the difference between 2.3 ms a problem
batched and 3.0 ms alone (vmap also runs every problem's LM loop until the slowest converges,
and optimistix's branches become selects that compute both sides), and the rest is each fit's
own host work. Each problem keeps its own convergence, result and failure, and its results are
those of `fit` on it alone (to rounding: tests/test_many.py). With an executor, the
fits are spread over its workers; any `concurrent.futures.Executor` works, e.g.
`ProcessPoolExecutor(mp_context=multiprocessing.get_context("spawn"))`, or on a cluster

    from dask.distributed import Client
    results = fitting.fit_many(problems, executor=Client(address).get_executor())

A worker that dies (segfault, out of memory) costs only its own problem: the problems that
were waiting in the broken pool are retried one by one in a fresh process, and a problem that
kills its worker again gets a failed `FitResult` whose `message` says why.
"""

import concurrent.futures as cf
import multiprocessing
from collections.abc import Iterable
from functools import partial

import jax
import numpy as np

import diffphong as dp

from . import _batch
from ._fit import fit
from ._problem import FitError
from ._result import FitResult, failure


THREADS = 2  # fit_many(batch="threads"): fits in flight at once


def _host(x):
    """Scenes and targets with NumPy leaves, so that a worker can unpickle them before JAX is configured."""
    return jax.tree.map(lambda a: np.asarray(a) if isinstance(a, jax.Array) else a, x)


def _job(problem, common: dict, converted: dict | None) -> dict:
    if isinstance(problem, dict):
        job = {**common, **problem}
    elif isinstance(problem, (tuple, list)) and len(problem) == 2:
        job = {**common, "targets": problem[0], "scenes": problem[1]}
    else:
        raise FitError("each problem must be a dict of fit() arguments or a (targets, scenes) pair")
    if "targets" not in job or "scenes" not in job:
        raise FitError("each problem needs 'targets' and 'scenes'")
    if converted is None:  # in this process: the user's own objects (a fit reuses a scene's terms by identity)
        return job
    # The same scene object stays one object after conversion, so a batch computes its terms once.
    scenes = job["scenes"]
    if id(scenes) not in converted:
        converted[id(scenes)] = (scenes, _host(scenes))  # the original is kept alive: its id stays unique
    job["targets"], job["scenes"] = _host(job["targets"]), converted[id(scenes)][1]
    return job


def run_job(job: dict, x64: bool) -> FitResult:
    """Run one fit (in this process or a worker); a bad problem gives a failed result, not an exception."""
    jax.config.update("jax_enable_x64", x64)
    job = dict(job)
    targets, scenes = job.pop("targets"), job.pop("scenes")
    try:
        with dp.bounded_programs():  # one fit of a study: where the program budget is kept
            return fit(targets, scenes, **job)
    except FitError as e:
        if job.get("throw"):
            raise
        return failure(f"bad problem: {e}", job)


def fit_many(problems: Iterable, *, executor: cf.Executor | None = None, batch: str | None = "serial",
             **common) -> list[FitResult]:
    """Fit many independent problems; results in the order of `problems`.

    **Arguments:**

    - `problems`: each a dict of `fit` keyword arguments including `targets` and `scenes`,
      or a `(targets, scenes)` pair.
    - `executor`: a `concurrent.futures.Executor` to spread the fits over; `None` runs them
      here, sharing compilations.
    - `batch`: in process, `"serial"` (per-scene work shared, fits one after another),
      `"threads"` (two `fit` calls at a time in threads: one's host work beside the other's
      compiled programs; the rasterization and terms of the last scene objects are reused as by
      `fit`), `"vmap"` (one vmapped program per group of same-shaped problems), `"map"`
      (`lax.map` over chunks) or `None` (plain `fit` calls).
    - `**common`: `fit` keyword arguments for every problem (a problem's own win).

    **Returns:** a list of `FitResult`; a problem that could not be fitted or whose worker
    died has `success=False` and the reason in `message`.
    """
    dp.check_option("batch", batch, _batch.MODES + ("threads", None))
    # For workers, NumPy leaves (`_host`); in this process the objects as given.
    converted: dict | None = None if executor is None else {}
    jobs = [_job(p, common, converted) for p in problems]
    x64 = bool(jax.config.jax_enable_x64)
    if executor is None:
        if batch is None:
            return [run_job(job, x64) for job in jobs]
        if batch == "threads":
            # Two fits at a time: one's host work (problem, diagnostics) beside the other's
            # compiled programs, which run without the GIL; each fit is `fit` on its own.
            with cf.ThreadPoolExecutor(max_workers=THREADS) as pool:
                return list(pool.map(partial(run_job, x64=x64), jobs))
        return _batch.run_batched([partial(run_job, job, x64) for job in jobs], mode=batch)
    futures = [executor.submit(run_job, job, x64) for job in jobs]
    results: list = [None] * len(jobs)
    broken = []
    for i, future in enumerate(futures):
        try:
            results[i] = future.result()
        except cf.BrokenExecutor:
            broken.append(i)
        except Exception as e:  # noqa: BLE001 - a worker's exception belongs to its problem
            results[i] = failure(f"{type(e).__name__}: {e}", jobs[i])
    for i in broken:
        results[i] = _retry_alone(jobs[i], x64)
    return results


def _retry_alone(job: dict, x64: bool) -> FitResult:
    context = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
        try:
            return pool.submit(run_job, job, x64).result()
        except cf.BrokenExecutor:
            return failure("the worker process died while fitting this problem (crash or out of memory)", job)
        except Exception as e:  # noqa: BLE001
            return failure(f"{type(e).__name__}: {e}", job)
