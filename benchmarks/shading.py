"""Times `render` (flat, Gouraud, Phong) of this checkout against a baseline checkout, in one process.

    PYTHONPATH=. python benchmarks/shading.py [--baseline ../main] [--repeats N] [--sizes 512 1024]

(`PYTHONPATH=.` so that this checkout's diffphong is timed, not an installed one.) The baseline
package is imported under another name from `--baseline` (a checkout with its kernel built), so
both run in this process on the same scenes: those of `benchmarks/render.py` (float32, two
coloured point lights; Gouraud with Blinn specular, Phong with Phong specular), warm calls,
medians of wall time and process CPU time (all threads; the steadier clock on a shared machine).
Both call this checkout's visibility kernel (XLA registers one handler per name), so the
difference is in shading. `max |diff|` is the largest difference between the two images.
"""

import argparse
import importlib.util
import os
import pathlib
import statistics
import sys
import time

import jax
import numpy as np

import diffphong

from .render import LIGHTS, MATERIAL, SPECULAR, meshes

SCENES = {"icosphere-5": 5, "stanford-bunny": "bunny", "icosphere-7": 7}


def import_baseline(root: pathlib.Path):
    """The `diffphong` package of another checkout, as module `diffphong_baseline`."""
    init = root / "diffphong" / "__init__.py"
    spec = importlib.util.spec_from_file_location("diffphong_baseline", init, submodule_search_locations=[str(init.parent)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    # XLA keeps one handler per FFI name: both packages call this checkout's kernel.
    module._compiled._register = diffphong._compiled._register
    return module


def scene_and_material(dp, mesh, size: int):
    """`benchmarks.render.scene_at`'s scene and material, built from package `dp`'s classes."""
    f = lambda x: np.asarray(x, np.float32)  # noqa: E731
    mesh = dp.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.vertex_normals))
    camera = dp.Camera(f((0.3, 0.5, 2.8)), f((0, 0, 0)), f((0, 1, 0)), f(45.0), size, size)
    scene = dp.Scene(mesh, camera, dp.PointLights(f(LIGHTS[0]), f(LIGHTS[1])), f(0.1))
    return scene, dp.Material(f(MATERIAL[0]), f(MATERIAL[1]), f(MATERIAL[2]), f(MATERIAL[3]))


def medians(fn, repeats: int) -> tuple[float, float]:
    jax.block_until_ready(fn())
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=pathlib.Path, default=pathlib.Path(__file__).resolve().parents[2] / "main")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    parser.add_argument("--scenes", nargs="+", default=["icosphere-5", "stanford-bunny"], choices=list(SCENES))
    parser.add_argument("--shadings", nargs="+", default=["flat", "gouraud", "phong"])
    args = parser.parse_args()
    base = import_baseline(args.baseline)
    print(f"jax {jax.__version__}, {os.cpu_count()} CPUs, baseline {args.baseline}, "
          f"median of {args.repeats} warm calls (ms, wall / cpu), float32")
    print(f"{'scene':>15} {'size':>5} {'shading':>8} {'baseline':>13} {'this':>13} {'speed-up':>11} {'max |diff|':>10}")
    for name, mesh in meshes(tuple(SCENES[s] for s in args.scenes), []):
        for size in args.sizes:
            old_scene, old_material = scene_and_material(base, mesh, size)
            new_scene, new_material = scene_and_material(diffphong, mesh, size)
            for shading in args.shadings:
                kw = dict(shading=shading, specular=SPECULAR[shading])
                old = lambda: base.render(old_scene, old_material, **kw)  # noqa: E731
                new = lambda: diffphong.render(new_scene, new_material, **kw)  # noqa: E731
                t_old, t_new = medians(old, args.repeats), medians(new, args.repeats)
                diff = float(np.max(np.abs(np.asarray(old()) - np.asarray(new()))))
                print(f"{name:>15} {size:>5} {shading:>8} {t_old[0]:>6.1f}/{t_old[1]:<6.1f} {t_new[0]:>6.1f}/{t_new[1]:<6.1f} "
                      f"{t_old[0] / t_new[0]:>5.2f}/{t_old[1] / t_new[1]:<5.2f} {diff:>10.1e}", flush=True)


if __name__ == "__main__":
    main()
