"""XLA's CPU defaults against diffphong's compiler options (`diffphong.compiler_options()`) on the fit's programs.

    python -m benchmarks.compiler_options [--repeats 15]

For the bundled sphere at 256² (noise-free, Phong shading), the default start grid and the
solve of a gray and an rgb fit are compiled twice in this process, once with XLA's defaults
and once with `diffphong.compiler_options()`, and each executable is run `--repeats` times.
Printed: compile seconds and median run milliseconds of each, their ratios, and each
program's fused kernels (`kernels`): on the CPU XLA spends about the same compile time on each
kernel whatever its size, so the count is what a program's compile time follows (compare the columns).
"""

import argparse
import re
import statistics
import sys
import time
from functools import partial


def _median_run(compiled, args, repeats: int) -> float:
    import jax

    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def kernels(compiled) -> int:
    """The fused kernels of a compiled program (its optimised HLO's `fusion` instructions): on the
    CPU each costs about the same compile time, whatever its size, so their number is what a
    program's compile time follows."""
    return len(re.findall(r" fusion\(", compiled.as_text()))


def measure(repeats: int = 15) -> list[dict]:
    """One row per (model, program): `compile_default`, `compile_ours` (s), `run_default`, `run_ours` (s),
    `kernels_default`, `kernels_ours`."""
    import jax
    import numpy as np

    import diffphong as dp
    from fitting import _fit
    from fitting._problem import build_problem

    from .fit import Problem

    options = dp.compiler_options()
    rows = []
    with jax.enable_x64(True):
        for model in ("gray", "rgb"):
            p = Problem("sphere", 256, model, "phong", "float64")
            problem = build_problem(p.target, p.scene, shading="phong", specular="phong", interpolation="perspective",
                                    two_sided=False, mask=None, weights=None)
            data = (problem.terms, problem.target, problem.weight)
            theta = np.asarray(_fit._start(model, problem))
            start_args = _fit.start_program(model, problem)[2]
            solve_args = (*data, theta, np.asarray([1.0, 1e-13]))  # the start, then (loss scale, atol)
            cfg = _fit._Config(model, "lm", "l2", 1e-10, 256, False, problem.unit_weight)  # as fit compiles it
            programs = (("start grid", partial(_fit._grid_start.__wrapped__, model), start_args),
                        ("solve", partial(_fit._solve, cfg=cfg), solve_args))
            for name, fun, args in programs:
                row = dict(model=model, program=name)
                for label, opts in (("default", None), ("ours", options)):
                    lowered = jax.jit(fun).lower(*args)
                    t = time.perf_counter()
                    compiled = lowered.compile(opts) if opts else lowered.compile()
                    row["compile_" + label] = time.perf_counter() - t
                    row["run_" + label] = _median_run(compiled, args, repeats)
                    row["kernels_" + label] = kernels(compiled)
                rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.compiler_options", description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=15, help="runs of each executable (default 15)")
    args = parser.parse_args(argv)
    import diffphong as dp

    print(f"diffphong.compiler_options(): {dp.compiler_options()}; 256², sphere, Phong shading; "
          f"medians of {args.repeats} runs")
    print(f"{'model':>5} {'program':>10}  {'compile: XLA':>12} {'ours':>6} {'ratio':>6}  {'run: XLA':>9} {'ours':>8} {'ratio':>6}"
          f"  {'kernels: XLA':>12} {'ours':>5}")
    for r in measure(args.repeats):
        print(f"{r['model']:>5} {r['program']:>10}  {r['compile_default']:11.2f}s {r['compile_ours']:5.2f}s"
              f" {r['compile_default'] / r['compile_ours']:5.2f}x  {1e3 * r['run_default']:7.2f}ms"
              f" {1e3 * r['run_ours']:6.2f}ms {r['run_default'] / r['run_ours']:5.2f}x"
              f"  {r['kernels_default']:12d} {r['kernels_ours']:5d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
