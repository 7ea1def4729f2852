"""How fast `diffphong fit` starts: a fresh process against a bare `python -c "import jax"`.

    python -m benchmarks.cli_start [--runs 5] [--size 256]

Renders the bundled scene to a target in a temporary folder, then times, in fresh processes
with `DIFFPHONG_CACHE_DIR` pointing at a temporary cache,

    diffphong fit TARGET --scene SCENE --model rgb --json OUT

with an empty cache (emptied before every run) and a warm one (after a first run), beside
`python -c "import jax"`. Each run also reports its own split, measured inside the process:
`import` (every module until the command starts), `trace` (Python tracing to jaxprs), `lower`
(jaxprs to StableHLO), `compile` (XLA compilation or loading it from the persistent cache),
and `rest` (the fit's own work: reading files, the solve, diagnostics, writing the JSON).
Intervals of one kind are merged where they nest or overlap, so nothing is counted twice in a
column; intervals of different kinds overlap where the fit compiles its solve in a thread beside
the start, so the columns can add up to more than the wall time (`rest` is the time outside all
of them). Medians of
`--runs` processes; the goals are <= 2x (warm) and <= 4x (empty) the bare import.
"""

import argparse
import json
import os
import pathlib
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
EVENTS = {
    "trace": "/jax/core/compile/jaxpr_trace_duration",
    "lower": "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "compile": "/jax/core/compile/backend_compile_duration",
}


def _union(intervals: list[tuple[float, float]]) -> float:
    """Total length of a union of intervals (nested traces are one interval)."""
    total, end = 0.0, -float("inf")
    for a, b in sorted(intervals):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def child(argv: list[str], report: pathlib.Path) -> int:
    """Run the command line in this process and write the split to `report`."""
    start = time.perf_counter()
    import jax.monitoring

    intervals: dict = {k: [] for k in EVENTS}
    names = {v: k for k, v in EVENTS.items()}

    def listen(event, seconds, **_):
        if event in names:
            now = time.perf_counter()
            intervals[names[event]].append((now - seconds, now))

    jax.monitoring.register_event_duration_secs_listener(listen)
    from diffphong._cli import build_parser, main

    build_parser(argv)  # imports the command's module, as main does first
    imported = time.perf_counter()
    code = main(argv)
    done = time.perf_counter()
    split = {"import": imported - start, **{k: _union(v) for k, v in intervals.items()}}
    # The fit compiles its solve in a thread while it makes the start (`fitting._fit._prefetch`):
    # intervals of different kinds can overlap, so `rest` is the time outside all of them.
    split["rest"] = done - imported - _union([i for v in intervals.values() for i in v])
    report.write_text(json.dumps(dict(split, code=code)))
    return code


def _timed(cmd: list[str], env: dict) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    return time.perf_counter() - t


def _fit_run(fit_argv: list[str], env: dict, tmp: pathlib.Path) -> dict:
    report = tmp / "split.json"
    # Python's own start-up (the interpreter, site) is in the wall time but not in the split.
    wall = _timed([sys.executable, "-m", "benchmarks.cli_start", "--child", str(report), "--", *fit_argv], env)
    out = json.loads(report.read_text())
    if out["code"] != 0:
        raise SystemExit(f"the fit exited with {out['code']}: {' '.join(fit_argv)}")
    return dict(out, wall=wall)


def _median(runs: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def measure(runs: int = 5, size: int = 256, model: str = "rgb") -> dict:
    """`{"bare": s, "empty": split, "warm": split}`: medians of `runs` fresh processes each (split: `wall` and its parts)."""
    with tempfile.TemporaryDirectory() as name:
        tmp = pathlib.Path(name)
        cache = tmp / "cache"
        env = {**os.environ, "DIFFPHONG_CACHE_DIR": str(cache), "PYTHONPATH": str(REPO)}
        env.pop("DIFFPHONG_COMPILATION_CACHE", None)
        target = tmp / "target.exr"
        scene = REPO / "diffphong" / "data" / "default.toml"
        dims = ["--width", str(size), "--height", str(size)]
        subprocess.run([sys.executable, "-m", "diffphong", "render", str(scene), "-o", str(target), *dims],
                       env={**env, "DIFFPHONG_COMPILATION_CACHE": "0"}, check=True, stdout=subprocess.DEVNULL, cwd=REPO)
        fit_argv = ["fit", str(target), "--scene", str(scene), "--model", model, "--json", str(tmp / "o.json"),
                    "--force"]
        if size != 256:
            raise SystemExit("--size other than the scene's 256 needs a scene file of that size")
        bare = [_timed([sys.executable, "-c", "import jax"], env) for _ in range(runs)]
        empty, warm = [], []
        for _ in range(runs):
            shutil.rmtree(cache, ignore_errors=True)
            empty.append(_fit_run(fit_argv, env, tmp))
        for _ in range(runs):
            warm.append(_fit_run(fit_argv, env, tmp))
    keys = ["wall", "import", *EVENTS, "rest"]
    return dict(bare=statistics.median(bare), **{label: {k: _median(rs, k) for k in keys}
                                                  for label, rs in (("empty", empty), ("warm", warm))})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.cli_start", description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="fresh processes per case (default 5)")
    parser.add_argument("--size", type=int, default=256, help="target width and height (default 256)")
    parser.add_argument("--model", default="rgb")
    parser.add_argument("--child", type=pathlib.Path, help=argparse.SUPPRESS)
    args, rest = parser.parse_known_args(argv)
    if args.child:
        return child(rest[1:] if rest[:1] == ["--"] else rest, args.child)
    result = measure(args.runs, args.size, args.model)
    base = result["bare"]
    print(f"diffphong fit (model {args.model}, {args.size}x{args.size}) in a fresh process, medians of {args.runs}")
    print(f"python -c 'import jax': {base:.2f} s")
    keys = ["import", *EVENTS, "rest"]
    print(f"{'cache':>6} {'wall':>7} {'ratio':>6} {'goal':>5}  " + " ".join(f"{k:>7}" for k in keys))
    for label, goal in (("empty", 4.0), ("warm", 2.0)):
        split = result[label]
        print(f"{label:>6} {split['wall']:6.2f}s {split['wall'] / base:5.2f}x {goal:4.1f}x  "
              + " ".join(f"{split[k]:6.2f}s" for k in keys))
    return 0


if __name__ == "__main__":
    sys.exit(main())
