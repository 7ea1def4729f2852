"""The fit's speed goals (issue 10), each measured side by side in one run.

    python -m benchmarks.fit_goals [--quick] [--out docs/fit-goals.md]

- **Whole call**: a warm `fitting.fit(target, scene, shading="phong", model="gray")` (the
  default solver and start) on the bundled sphere at 256², noise-free, against
  `scipy.optimize.least_squares` (trf, 2-point differences) on the numpy model of the same
  image with the rasterisation and terms precomputed for it (`benchmarks.fit.numpy_model`),
  from the fit benchmark's start; the call is timed with the default `solver="lm"`
  (`fitting._closed_form.ClosedFormLM`) and with `solver="optimistix-lm"`, each call with the
  same scene object (as a study fitting many targets of one scene: the rasterization and terms
  of the call before are reused, as scipy's precomputed model is), and the default also with
  a new, equal scene object each call (nothing reused); two rounds of the default's calls (back
  to back, as a study's loop calls it) alternate with two of scipy's solves.
- **Iteration**: one step of the default solver (`fitting._closed_form.ClosedFormLM.step`,
  jitted alone) against one evaluation of the model image over the same rows
  (`fitting._closed_form.model_image_of`).
- **fit_many**: fits per second of `fitting.fit_many(...)` with `batch="serial"` (the default),
  `batch="threads"` and `batch="vmap"` against as many `fit` calls one after another
  (`benchmarks.fit_many_throughput`); the goal's verdict reads the faster mode.
- **Command line**: `diffphong fit` in a fresh process against `python -c "import jax"`
  (`benchmarks.cli_start`).
- **Memory**: peak resident memory of a fresh process fitting a 1024² rgb target.
- **Compiler options**: the start grid and solve compiled with XLA's CPU defaults and with
  `diffphong.compiler_options()` (`benchmarks.compiler_options`).

Times are medians of repeats in this process; the machine is shared, so compare ratios.
"""

import argparse
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np

from ._common import median_seconds

MANY_MODES = ("serial", "threads", "vmap")


def whole_fit(repeats: int) -> dict:
    """The default fit's whole call (calls back to back) and scipy's solve, in two alternating
    rounds of each (so that a slow spell of this shared machine falls on both sides); then the
    call with a new scene object each call, and optimistix-lm's call."""
    from scipy.optimize import least_squares

    import diffphong as dp
    import fitting

    from .fit import Problem, numpy_model, rel_error

    p = Problem("sphere", 256, "gray", "phong", "float64")
    residual, x0, lower = numpy_model(p)

    def scipy_solve():
        return least_squares(residual, x0, jac="2-point", method="trf", bounds=(lower, np.inf), ftol=1e-15, xtol=1e-15,
                             gtol=1e-15)

    kw = dict(shading="phong", model="gray")
    s = p.scene
    # A new (equal) scene object each call: nothing of the last call's rasterization and terms
    # is reused (build_problem matches scenes by identity).
    fresh = [dp.Scene(s.mesh, s.camera, s.lights, s.ambient) for _ in range(repeats + 1)]
    fitting.fit(p.target, fresh.pop(), **kw)  # compiles
    fitting.fit(p.target, p.scene, **kw)  # rasterizes p.scene
    scipy_result = scipy_solve()
    times: dict = {"call": [], "solve": [], "scipy": []}
    for _ in range(2):  # two rounds of each, alternating: a drift of the machine's speed falls on both
        for _ in range(repeats):  # back to back, as a study's loop over targets calls fit
            t = time.perf_counter()
            result = fitting.fit(p.target, p.scene, **kw)
            times["call"].append(time.perf_counter() - t)
            times["solve"].append(result.run_seconds)
        for _ in range(max(repeats // 2, 3)):
            t = time.perf_counter()
            scipy_solve()
            times["scipy"].append(time.perf_counter() - t)
    # After those (a call with another scene object would replace the kept terms of p.scene).
    out = {k: statistics.median(v) for k, v in times.items()}
    out["fresh_call"] = median_seconds(lambda: fitting.fit(p.target, fresh.pop(), **kw), repeats - 1)
    out.update(steps=result.num_steps, error=rel_error(result.params, p.truth),
               scipy_error=rel_error(scipy_result.x, p.truth))
    optx = dict(kw, solver="optimistix-lm")
    fitting.fit(p.target, p.scene, **optx)  # compiles
    calls, solves = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        result = fitting.fit(p.target, p.scene, **optx)
        calls.append(time.perf_counter() - t)
        solves.append(result.run_seconds)
    return dict(out, optx_call=statistics.median(calls), optx_solve=statistics.median(solves),
                optx_steps=result.num_steps, optx_error=rel_error(result.params, p.truth))


def iteration(repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    import diffphong as dp

    from fitting._closed_form import ClosedFormLM, model_image_of, normal_in_y
    from fitting._model import from_physical, get_model
    from fitting._problem import build_problem
    from fitting._tiles import tile_rows

    from .fit import Problem

    p = Problem("sphere", 256, "gray", "phong", "float64")
    problem = build_problem(p.target, p.scene, shading="phong", specular="phong", interpolation="perspective",
                            two_sided=False, mask=None, weights=None)
    model = get_model("gray")
    theta = jnp.asarray([0.3, 0.5, 0.4, 20.0])
    y = from_physical(model, theta)
    # As the fit's solve passes them: no weights for a problem whose counted values all have weight 1.
    sqrt_w = None if problem.unit_weight else jnp.sqrt(problem.weight)
    args = (problem.terms, problem.target, sqrt_w, jnp.asarray(0.01))
    solver = ClosedFormLM(rtol=1e-10, atol=1e-14, normal=normal_in_y(model))
    state = solver.init(None, y, args, {}, None, None, frozenset())
    # Both compiled as the fit compiles its programs (diffphong.jit: diffphong's XLA options).
    step = dp.jit(lambda y, state, args: solver.step(None, y, args, {}, state, frozenset())[:2])
    state = jax.block_until_ready(step(y, state, args)[1])  # past the first (zero) step
    # The model image over the same rows as the step's pass: the tiles of the problem's class that hold rows.
    image = dp.jit(lambda terms, theta: model_image_of(model, terms, theta))
    calls = {"step": lambda: step(y, state, args), "image": lambda: image(problem.terms, theta)}
    times: dict = {name: [] for name in calls}
    for call in calls.values():
        jax.block_until_ready(call())
    for _ in range(repeats):  # alternating, so that a slow spell of the machine falls on both
        for name, call in calls.items():
            t = time.perf_counter()
            jax.block_until_ready(call())
            times[name].append(time.perf_counter() - t)
    rows = int(problem.terms.tiles) * tile_rows(problem.terms.rows)
    return dict(step=statistics.median(times["step"]), image=statistics.median(times["image"]), rows=rows)


def memory() -> dict:
    import diffphong as dp

    from .fit import TRUTH, _child, default_scene, material

    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "1024.npy"
        np.save(path, np.asarray(dp.render(default_scene(1024), material(TRUTH["rgb"]), shading="phong")))
        return _child(path, 1024, "rgb", None)


def _verdict(ok: bool, note: str = "") -> str:
    return "met" if ok else "not met" + (f" ({note})" if note else "")


def report(w: dict, it: dict, many: list[dict], cli: dict, mem: dict, seconds: float, xla: list[dict]) -> str:
    ms = lambda s: f"{1e3 * s:.1f} ms"  # noqa: E731
    per = it["step"] / it["image"]
    by_count = {r["count"]: r for r in many}
    q = w["scipy"] / w["call"]
    goals = [
        ("Whole warm `fitting.fit` at 256² (gray, phong) >= 20x faster than scipy, both to 1e-6",
         f"default lm {ms(w['call'])} (error {w['error']:.1e}) vs scipy {ms(w['scipy'])} (error"
         f" {w['scipy_error']:.1e}): {q:.1f}x; optimistix-lm {ms(w['optx_call'])}: {w['scipy'] / w['optx_call']:.1f}x",
         _verdict(q >= 20 and w["error"] <= 1e-6 and w["scipy_error"] <= 1e-6, f"{q:.1f}x of 20x")),
        ("(reported) the whole call with a new scene object each call (no rasterization or terms reused)",
         f"{ms(w['fresh_call'])}: {w['scipy'] / w['fresh_call']:.1f}x", "-"),
        ("(reported) the solve alone against scipy",
         f"lm {ms(w['solve'])} ({w['steps']} steps): {w['scipy'] / w['solve']:.1f}x; optimistix-lm"
         f" {ms(w['optx_solve'])} ({w['optx_steps']} steps): {w['scipy'] / w['optx_solve']:.1f}x", "-"),
        ("One iteration (default lm) <= 2 model-image evaluations",
         f"step {ms(it['step'])} vs image {ms(it['image'])} ({it['rows']} rows): {per:.2f}", _verdict(per <= 2, f"{per:.1f}")),
    ]
    if 32 in by_count:
        r = by_count[32]
        best = min(MANY_MODES, key=lambda m: r[m])
        ratio = r["fit"] / r[best]
        goals.append(("`fit_many` of 32 targets at 128² in process >= 5x the throughput of 32 `fit` calls",
                      f"{32 / r[best]:.1f} (batch={best!r}, the faster mode) vs {32 / r['fit']:.1f} fits/s: {ratio:.1f}x",
                      _verdict(ratio >= 5, f"{ratio:.1f}x")))
    bare = cli["bare"]
    for label, goal in (("warm", 2.0), ("empty", 4.0)):
        wall = cli[label]["wall"]
        goals.append((f"`diffphong fit ... --model rgb` in a fresh process, {label} cache, <= {goal:g}x `python -c 'import jax'`",
                      f"{wall:.2f} s vs {bare:.2f} s: {wall / bare:.1f}x", _verdict(wall / bare <= goal, f"{wall / bare:.1f}x")))
    peak = mem["rss_peak_kb"] / 1024
    goals.append(("Peak memory of a 1024² rgb fit reported (stretch: under 500 MiB)",
                  f"{peak:.0f} MiB (of which {mem['rss_before_kb'] / 1024:.0f} MiB before the fit); fit call {mem['fit_s']:.1f} s",
                  "reported; stretch " + ("met" if peak < 500 else "not met")))
    lines = ["# Fit speed: issue 10's goals", "",
             f"Generated by `python -m benchmarks.fit_goals` ({seconds / 60:.1f} min); every number below was measured"
             " in that one run, on this machine (2 cores, shared: compare ratios).", "",
             "| goal | measured | verdict |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in goals]
    lines += ["", "## Whole call", "",
              "| method | time | steps | error |", "|---|---|---|---|",
              f"| `fitting.fit` (default `lm`), whole call | {ms(w['call'])} | {w['steps']} | {w['error']:.1e} |",
              f"| of which the solve | {ms(w['solve'])} | | |",
              f"| the same call, a new scene object each call | {ms(w['fresh_call'])} | | |",
              f"| `fitting.fit(solver='optimistix-lm')`, whole call | {ms(w['optx_call'])} | {w['optx_steps']} | {w['optx_error']:.1e} |",
              f"| of which the solve | {ms(w['optx_solve'])} | | |",
              f"| scipy `least_squares` (trf), solve alone | {ms(w['scipy'])} | | {w['scipy_error']:.1e} |",
              "", "## fit_many in process (128², gray, 1% noise)", "",
              "| problems | `fit` x N, fits/s | " + " | ".join(f"`batch={m!r}`, fits/s (ratio)" for m in MANY_MODES)
              + " | max rel. difference |", "|---|---|" + "---|" * len(MANY_MODES) + "---|"]
    lines += [f"| {r['count']} | {r['count'] / r['fit']:.1f} | "
              + " | ".join(f"{r['count'] / r[m]:.1f} ({r['fit'] / r[m]:.1f}x)" for m in MANY_MODES)
              + f" | {max(r['diff_' + m] for m in MANY_MODES):.1e} |" for r in many]
    lines += ["", "## Command line in a fresh process (256², rgb)", "",
              f"`python -c 'import jax'`: {bare:.2f} s. Split measured inside the process (trace, lower, compile from"
              " `jax.monitoring`). The fit compiles its solve in a thread beside the start, so trace, lower and"
              " compile can overlap and add up to more than the wall time; rest is the time outside all of them.", "",
              "| cache | wall | ratio | import | trace | lower | compile | rest |", "|---|---|---|---|---|---|---|---|"]
    for label in ("empty", "warm"):
        c = cli[label]
        lines.append(f"| {label} | {c['wall']:.2f} s | {c['wall'] / bare:.1f}x | " + " | ".join(
            f"{c[k]:.2f} s" for k in ("import", "trace", "lower", "compile", "rest")) + " |")
    lines += ["", "## XLA's CPU defaults against diffphong's compiler options (256², sphere, Phong shading)", "",
              "`benchmarks.compiler_options`: each program compiled both ways in this process; run times are medians;"
              " kernels: the fused kernels of the compiled program (on the CPU each costs about the same compile time).", "",
              "| model | program | compile, XLA defaults | compile, ours | ratio | run, XLA defaults | run, ours | ratio"
              " | kernels, XLA defaults | kernels, ours |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['model']} | {r['program']} | {r['compile_default']:.2f} s | {r['compile_ours']:.2f} s |"
              f" {r['compile_default'] / r['compile_ours']:.2f}x | {ms(r['run_default'])} | {ms(r['run_ours'])} |"
              f" {r['run_default'] / r['run_ours']:.2f}x | {r['kernels_default']} | {r['kernels_ours']} |" for r in xla]
    lines += ["", "## Reproduce", "", "    python -m benchmarks.fit_goals --out docs/fit-goals.md", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.fit_goals", description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and problems (about two minutes)")
    parser.add_argument("--out", type=pathlib.Path, help="write the markdown page here (default: print it)")
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from . import cli_start, compiler_options, fit_many_throughput

    start = time.perf_counter()
    repeats = 3 if args.quick else 9
    w = whole_fit(repeats)
    it = iteration(5 if args.quick else 21)
    many = fit_many_throughput.measure(128, [1, 8, 32] if args.quick else [1, 8, 32, 128], "gray", list(MANY_MODES),
                                       1 if args.quick else 3)
    cli = cli_start.measure(1 if args.quick else 5)
    mem = memory()
    xla = compiler_options.measure(5 if args.quick else 15)
    text = report(w, it, many, cli, mem, time.perf_counter() - start, xla)
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
