"""Run the test suite in two pytest processes at once, each a half of the files (the README's test command).

    python tests/run_suite.py [-j N] [--per-file] [--timeout S] [pytest options...]

`python -m pytest -q` runs the whole suite in one process: it passed here in 840 s (784 tests, one
process, peak resident memory 3.2 GB, 2026-12-22); a long process keeps at most
`diffphong.set_program_budget` compiled programs, so it no longer runs out of memory mappings.
This script is only faster, on a machine with two cores or more: it splits the files into `-j`
groups (default: two, or one per core where fewer) of about equal measured time and runs each
group in one pytest process, the groups at once. `--per-file` runs one process per file instead,
`-j` at a time (a fresh start for each: slower, by each process's start-up). `python -m pytest
tests/test_x.py` works as usual for one file.

Each group's last line is printed as it ends, and the whole output of any that failed. Exit
status: 0 when every process passed, 1 otherwise.
"""

import argparse
import concurrent.futures as cf
import os
import pathlib
import subprocess
import sys
import time

import xla_flags  # tests/: the flags the tests compile with

HERE = pathlib.Path(__file__).resolve().parent
# Each file's measured time in seconds, its own process (one run of `--per-file` on 2 cores, 2026-12-22);
# a file not listed counts as the median.
SECONDS = {"test_fit_speed.py": 87, "test_render.py": 81, "test_shadows.py": 73, "test_raster_backends.py": 72,
           "test_fit.py": 71, "test_catalog.py": 60, "test_closed_form.py": 47, "test_lights.py": 46,
           "test_select.py": 40, "test_bench.py": 34, "test_stability.py": 31, "test_albedo.py": 31,
           "test_many.py": 30, "test_properties.py": 29, "test_cli_fit.py": 25, "test_budget.py": 19,
           "test_package.py": 19, "test_falloff.py": 19, "test_corpus.py": 19, "test_mitsuba.py": 18,
           "test_size_classes.py": 18, "test_soak.py": 17, "test_nothing_lost.py": 17, "test_lighting.py": 17,
           "test_cli.py": 14, "test_mesh.py": 12, "test_cache.py": 11, "test_scene_file.py": 5, "test_image_io.py": 4}


def seconds(path: pathlib.Path) -> float:
    """A file's measured time (`SECONDS`), or the median of them where it is not listed."""
    return SECONDS.get(path.name, sorted(SECONDS.values())[len(SECONDS) // 2])


def files() -> list[pathlib.Path]:
    """The test files, the longest first (measured, `SECONDS`)."""
    return sorted(sorted(HERE.glob("test_*.py")), key=lambda p: -seconds(p))


def groups(paths: list[pathlib.Path], n: int) -> list[list[pathlib.Path]]:
    """`paths` (the longest first) in `n` groups of about equal measured time: each file goes to the group
    with the least time so far (longest processing time first)."""
    out, totals = [[] for _ in range(n)], [0.0] * n
    for p in paths:
        i = totals.index(min(totals))
        out[i].append(p)
        totals[i] += seconds(p)
    return [g for g in out if g]


def run(paths: list[pathlib.Path], extra: list[str], timeout: float) -> tuple[str, int, float, str]:
    """One pytest process over `paths`: its name, exit status, seconds and output."""
    name = paths[0].name if len(paths) == 1 else f"{len(paths)} files ({paths[0].name}, ...)"
    start = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra,
                               *map(str, paths)], cwd=HERE.parent, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, check=False, timeout=timeout)
    except subprocess.TimeoutExpired as e:  # the child is killed; what it printed so far is kept
        out = e.stdout.decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")
        return name, 124, time.perf_counter() - start, f"{out}\nkilled after {timeout:.0f} s (--timeout)"
    return name, proc.returncode, time.perf_counter() - start, proc.stdout


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-j", "--jobs", type=int, default=min(2, os.cpu_count() or 1), help="processes at a time")
    parser.add_argument("--per-file", action="store_true", help="one process per test file, -j at a time")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds one process may take (default 1800)")
    args, extra = parser.parse_known_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    if not args.timeout > 0:
        parser.error(f"--timeout must be positive, got {args.timeout}")
    start, failed, paths = time.perf_counter(), [], files()
    xla_flags.accepted()  # asked once here, not by every process
    batches = [[p] for p in paths] if args.per_file else groups(paths, args.jobs)
    with cf.ThreadPoolExecutor(args.jobs) as pool:
        for future in cf.as_completed([pool.submit(run, b, extra, args.timeout) for b in batches]):
            name, code, took, output = future.result()
            last = output.strip().splitlines()[-1] if output.strip() else "(no output)"
            print(f"{name:28s} {took:6.1f} s  {last}", flush=True)
            if code not in (0, 5):  # 5: no test collected (e.g. all deselected by -k)
                failed.append((name, code, output))
    for name, code, output in failed:
        print(f"\n===== {name}: exit status {code} =====\n{output}")
    total = time.perf_counter() - start
    print(f"\n{len(failed)} of {len(batches)} test processes failed; {total:.0f} s in all" if failed
          else f"\nall {len(paths)} test files passed in {total:.0f} s ({len(batches)} processes)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
