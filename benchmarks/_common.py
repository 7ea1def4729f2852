"""`python -m benchmarks [render|fit|all]`: our renderer and fitter timed beside their peers, in one process.

Writes to `--out` (default `bench-results/`): `benchmarks.csv` (every measurement, one row
each), PNG charts and `benchmarks.md` (the summary, with the machine it ran on and which of
the issue's goals are met). `--docs` writes the same into the repository's `docs/`.

Every time is the median of repeated calls after a warm-up call, with the min-max spread;
the warm-up's excess over the median is reported as compile time. Render peers: OpenGL on
Mesa's llvmpipe (`benchmarks.gl`). Fit peers: `scipy.optimize.least_squares` on a numpy
model of the same image, and Adam on `diffphong.render` (`benchmarks.fit`).
"""

import argparse
import csv
import math
import os
import pathlib
import platform
import time
from dataclasses import dataclass

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "meshes"


@dataclass(frozen=True)
class Level:
    """How much to measure: `full` (~15 min on 2 cores), `quick` (~1 min) or `smoke` (seconds, for tests)."""

    name: str
    repeats: int  # timed calls after the warm-up (fewer when `budget_s` is spent)
    budget_s: float  # stop repeating a case after this much time (at least 3 calls)
    render_meshes: tuple  # icosphere subdivisions, then "bunny" where present
    render_sizes: tuple
    shadings: tuple
    fit_size: int  # the size of the speed-accuracy front
    solvers: tuple
    budgets: tuple  # max_steps of each point of our solvers' fronts
    fit_sizes: tuple  # time to 1e-4 vs image size
    matrix_sizes: tuple
    matrix_meshes: tuple
    matrix_models: tuple
    matrix_shadings: tuple
    matrix_dtypes: tuple
    adam_seconds: float  # Adam's time limit per run
    subprocesses: bool  # cold-start and memory runs in fresh processes
    bandwidth_mb: int


LEVELS = {
    "full": Level(
        "full", 10, 2.0, (3, 5, 7, "bunny"), (128, 256, 512, 1024), ("flat", "gouraud", "phong"),
        256, ("lm", "optimistix-lm", "dogleg", "gauss-newton", "bfgs", "varpro"), (1, 2, 4, 8, 16, 32, 64, 128),
        (64, 128, 256, 512), (64, 256), ("sphere", "spot"), ("gray", "rgb"), ("phong", "gouraud"),
        ("float64", "float32"), 20.0, True, 256,
    ),
    "quick": Level(
        "quick", 3, 0.5, (3, "bunny"), (256,), ("gouraud", "phong"),
        128, ("lm", "varpro"), (2, 8, 64), (64, 128), (128,), ("sphere",), ("gray", "rgb"), ("phong",),
        ("float64",), 3.0, False, 64,
    ),
    "smoke": Level(
        "smoke", 2, 0.2, (2,), (64,), ("gouraud",),
        64, ("lm",), (64,), (64,), (64,), ("sphere",), ("gray",), ("phong",), ("float64",), 0.5, False, 16,
    ),
}


def median_seconds(fn, repeats: int, *others) -> float | tuple:
    """The median wall time (s) of `repeats` calls of `fn` after one warm-up call; with `others`, of each
    of `fn, *others` (a tuple), their calls interleaved so that a slow spell of a shared machine falls on
    all of them alike."""
    import statistics

    fns = (fn, *others)
    for f in fns:
        f()
    times = [[] for _ in fns]
    for _ in range(repeats):
        for f, out in zip(fns, times):
            t = time.perf_counter()
            f()
            out.append(time.perf_counter() - t)
    medians = tuple(statistics.median(t) for t in times)
    return medians if others else medians[0]


def measure(fn, repeats: int, budget_s: float) -> dict:
    """Call `fn` once (warm-up: compilation), then up to `repeats` times; times in seconds."""
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    times: list[float] = []
    while len(times) < repeats and (len(times) < 3 or sum(times) < budget_s):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    median = float(np.median(times))
    return dict(
        median_s=median, min_s=min(times), max_s=max(times), repeats=len(times),
        first_s=first, compile_s=max(first - median, 0.0),
    )


class Progress:
    """A tqdm bar over the cases of a run (plain dots where tqdm is absent or output is not a terminal)."""

    def __init__(self, total: int, desc: str):
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="case", leave=False, disable=None)
        except ImportError:
            self.bar = None

    def step(self, label: str = "") -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(label, refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def machine() -> dict:
    """CPU model, core count and the versions that decide the numbers."""
    import jax
    import optimistix

    cpu = platform.processor() or "unknown"
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "cpu": cpu,
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "jax": jax.__version__,
        "optimistix": optimistix.__version__,
    }
    for name in ("scipy", "optax", "OpenGL"):
        try:
            info[name if name != "OpenGL" else "pyopengl"] = __import__(name).__version__
        except ImportError:
            info[name if name != "OpenGL" else "pyopengl"] = "absent"
    return info


def write_csv(rows: list[dict], path: pathlib.Path) -> None:
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _cell(row.get(k)) for k in keys})


def _cell(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return "" if v is None else v


def main(args: argparse.Namespace, out: pathlib.Path) -> int:
    """The speed benchmark (`what` in render, fit, all), writing into `out`."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    import jax

    jax.config.update("jax_enable_x64", True)  # float32 cases pass float32 arrays explicitly
    # Compile times here must be compiles, not loads from the persistent cache diffphong turns on.
    jax.config.update("jax_enable_compilation_cache", False)

    from . import fit as _bench_fit, render as _bench_render, report as _bench_report  # noqa: I001

    level = LEVELS["smoke" if args.smoke else "quick" if args.quick else "full"]
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    notes: list[str] = ["JAX's persistent compilation cache is off in the benchmark process: compile times are compiles."]
    info = machine()
    load = os.getloadavg()[0]  # other processes on a shared machine skew every time below
    start = time.perf_counter()
    if args.what in ("render", "all"):
        info["mesa"] = _bench_render.run(level, rows, notes)
        info["render benchmark"] = f"{time.perf_counter() - start:.0f} s"
    if args.what in ("fit", "all"):
        fit_start = time.perf_counter()
        _bench_fit.run(level, rows, notes)
        info["fit benchmark"] = f"{time.perf_counter() - fit_start:.0f} s"
    info["seconds"] = time.perf_counter() - start
    info["load average (1 min) at start, end"] = f"{load:.1f}, {os.getloadavg()[0]:.1f}"
    info["level"] = level.name
    write_csv(rows, out / "benchmarks.csv")
    summary = _bench_report.write(rows, notes, info, out)
    print(summary)
    print(f"wrote {out / 'benchmarks.md'}, {out / 'benchmarks.csv'} and charts in {info['seconds']:.0f} s")
    return 0


BENCH_OUTPUTS = ("benchmarks.md", "benchmarks.csv")


def add_output_options(parser) -> None:
    """`--out DIR`, `--docs` (the repository's docs/) and `--force`, as `output_folder` reads them."""
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("bench-results"))
    parser.add_argument("--docs", action="store_true", help="write into the repository's docs/")
    parser.add_argument("--force", action="store_true", help="replace results already in the output folder")


def output_folder(args, names) -> pathlib.Path:
    """The folder a run writes `names` to (`--docs`: the repository's docs/, else `--out`), refused
    where it holds them already unless `--force` (`check_outputs`)."""
    out = REPO / "docs" if args.docs else args.out
    check_outputs(out, names, args.force)
    return out


def check_outputs(out: pathlib.Path, names, force: bool) -> None:
    """Refuse to replace existing results in `out` unless `force`: they may be someone's only copy."""
    existing = [n for n in names if (out / n).exists()]
    if existing and not force:
        raise SystemExit(f"benchmarks: error: {out} already holds {', '.join(existing)}; pass --force to replace them")
