"""How long the first `fitting.fit` of a new scene takes in a fresh process: issue 24's goal.

    python -m benchmarks.first_fit [--runs 5] [--sizes 256 1024] [--model auto]

Each run is a fresh `python` process with no compilation cache: it renders the bundled default
scene (`diffphong.DEFAULT_SCENE`, its camera at `size`², 1% Gaussian noise of the peak) and
times the one call `fitting.fit(target, scene, options, model=MODEL)` (default `auto`, the
ladder of five models), compilation included; the render before it compiles the rasterization
of its own size, which the fit's size-classed programs do not share. Also reported, from
`jax.monitoring` inside the call: the executables made, and the XLA compile time summed over
them (the compile thread overlaps the main thread, so it can exceed what it adds to the wall
time). Prints the median over `--runs` processes per size beside the goal (<= 3 s at 256²,
<= 5 s at 1024²).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys

GOALS = {256: 3.0, 1024: 5.0}

CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import diffphong as dp, fitting
size, model = int(sys.argv[1]), sys.argv[2]
made = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, seconds, **_: made.append(seconds) if event == "/jax/core/compile/backend_compile_duration" else None)
loaded = dp.load_scene(dp.DEFAULT_SCENE)
camera = dp.Camera.look_at(np.asarray(loaded.scene.camera.eye), (0.0, 0.0, 0.0), fov_y=45.0, width=size, height=size)
scene = dp.Scene(loaded.scene.mesh, camera, loaded.scene.lights, loaded.scene.ambient)
clean = np.asarray(dp.render(scene, loaded.material, loaded.options))
target = clean + 0.01 * clean.max() * np.random.default_rng(0).standard_normal(clean.shape)
made.clear()
start = time.perf_counter()
result = fitting.fit(target, scene, loaded.options, model=model)
wall = time.perf_counter() - start
print(json.dumps(dict(wall=wall, programs=len(made), compile=sum(made), model=result.model, success=result.success)))
"""


def run_once(size: int, model: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "DIFFPHONG_CACHE"))}
    env["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    out = subprocess.run([sys.executable, "-c", CHILD, str(size), model], capture_output=True, text=True, env=env,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.first_fit", description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--model", default="auto")
    args = parser.parse_args(argv)
    print(f"first fitting.fit(model={args.model!r}) of the default scene in a fresh process, 1% noise;"
          f" medians of {args.runs} processes")
    print("| size | wall s (median) | runs | programs | XLA compile s (summed) | model chosen | goal |")
    print("|---|---|---|---|---|---|---|")
    for size in args.sizes:
        runs = [run_once(size, args.model) for _ in range(args.runs)]
        walls = [r["wall"] for r in runs]
        goal = GOALS.get(size)
        met = "" if goal is None else f"<= {goal:g} s: {'met' if statistics.median(walls) <= goal else 'not met'}"
        print(f"| {size}² | {statistics.median(walls):.2f} | {', '.join(f'{w:.2f}' for w in walls)} |"
              f" {statistics.median(r['programs'] for r in runs):g} | {statistics.median(r['compile'] for r in runs):.2f} |"
              f" {runs[0]['model']} | {met} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
