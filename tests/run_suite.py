"""Run the test suite one file per pytest process, two processes at a time (the README's test command).

    python tests/run_suite.py [-j N] [pytest options...]

Why not one `python -m pytest` process: on jaxlib 0.10.2 (CPU), a process that has compiled a
few hundred XLA programs segfaults inside XLA, in `backend_compile_and_load` or in
`executable.serialize()`, at a test that passes alone and in smaller groups (seen in CI at
test 418 of 578, in a pytest-xdist worker after ~150). A fresh process per test file keeps
each under ~100 compilations, and a crash, should one happen, fails its file with the
output that shows it instead of ending the whole run. `python -m pytest tests/test_x.py`
works as usual for one file.

Files are started heaviest first (the list below, measured with `--durations=0`), so that
the two processes finish together; any other file follows in name order. Exit status: 0
when every file passed, 1 otherwise.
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
# Files in order of their measured test time (one run on 2 cores, 2026-12-16), largest first.
HEAVY = ["test_catalog.py", "test_render.py", "test_raster_backends.py", "test_fit_speed.py", "test_fit.py",
         "test_select.py", "test_properties.py", "test_stability.py", "test_cli_fit.py"]


def files() -> list[pathlib.Path]:
    found = sorted(HERE.glob("test_*.py"))
    rank = {name: i for i, name in enumerate(HEAVY)}
    return sorted(found, key=lambda p: (rank.get(p.name, len(HEAVY)), p.name))


def run_file(path: pathlib.Path, extra: list[str], timeout: float) -> tuple[pathlib.Path, int, float, str]:
    start = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra, str(path)],
                              cwd=HERE.parent, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              check=False, timeout=timeout)
    except subprocess.TimeoutExpired as e:  # the child is killed; what it printed so far is kept
        out = e.stdout.decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")
        return path, 124, time.perf_counter() - start, f"{out}\nkilled after {timeout:.0f} s (--timeout)"
    return path, proc.returncode, time.perf_counter() - start, proc.stdout


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-j", "--jobs", type=int, default=min(2, os.cpu_count() or 1), help="processes at a time")
    parser.add_argument("--timeout", type=float, default=1200.0, help="seconds one file may take (default 1200)")
    args, extra = parser.parse_known_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    if not args.timeout > 0:
        parser.error(f"--timeout must be positive, got {args.timeout}")
    start, failed, paths = time.perf_counter(), [], files()
    xla_flags.accepted()  # asked once here, not by every file's process
    with cf.ThreadPoolExecutor(args.jobs) as pool:
        for future in cf.as_completed([pool.submit(run_file, p, extra, args.timeout) for p in paths]):
            path, code, seconds, output = future.result()
            last = output.strip().splitlines()[-1] if output.strip() else "(no output)"
            print(f"{path.name:28s} {seconds:6.1f} s  {last}", flush=True)
            if code not in (0, 5):  # 5: no test collected (e.g. all deselected by -k)
                failed.append((path, code, output))
    for path, code, output in failed:
        print(f"\n===== {path.name}: exit status {code} =====\n{output}")
    total = time.perf_counter() - start
    print(f"\n{len(failed)} of {len(paths)} test files failed; {total:.0f} s in all" if failed
          else f"\nall {len(paths)} test files passed in {total:.0f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
