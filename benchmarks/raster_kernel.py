"""Times `rasterize` with the compiled and the JAX visibility backends, in one process.

    python benchmarks/raster_kernel.py [--repeats N] [--sizes 256 512 1024]

Float32 scenes as in the render benchmark (icosphere-3, icosphere-5, the Stanford bunny where
../shared/meshes has it), warm calls, medians. `rasterize` includes the fragments (JAX on both
backends); the visibility columns time the face ids alone: the JAX scatter z-buffer, and the
kernel on 1 and 2 threads. Last, how many pixels' face ids differ between the backends
(only where rounding decides; see tests/test_raster_backends.py).
"""

import argparse
import os
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

import diffphong as dp
from diffphong import _compiled
from diffphong._raster import _chunk_size, _default_window, _visibility

BUNNY = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "meshes" / "stanford-bunny.obj"


def meshes():
    for level in (3, 5):
        tm = trimesh.creation.icosphere(subdivisions=level)
        yield f"icosphere-{level}", dp.Mesh(np.asarray(tm.vertices, np.float32), tm.faces)
    if BUNNY.exists():
        mesh = dp.load_mesh(BUNNY).normalized()
        yield "bunny", jax.tree.map(lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a, mesh)


def median_ms(fn, repeats):
    fn()  # compile / warm up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    args = parser.parse_args()
    if not _compiled.available():
        raise SystemExit(_compiled.missing_message())
    print(f"jax {jax.__version__}, {os.cpu_count()} CPUs, median of {args.repeats} warm calls (ms), float32")
    print(f"{'':>18} {'rasterize':^26} {'visibility only':^40}")
    print(f"{'scene':>12} {'size':>5} {'compiled':>8} {'jax':>8} {'ratio':>6}   {'jax':>8} {'1 thr':>7} {'2 thr':>7} "
          f"{'ratio':>6} {'1/2':>5} {'ids differ':>10}")
    for name, mesh in meshes():
        for size in args.sizes:
            cam = dp.Camera.look_at((0.6, 1.0, 2.8), (0.0, 0.0, 0.0), fov_y=50.0, width=size, height=size)
            cam = jax.tree.map(lambda a: a.astype(jnp.float32), cam)
            scene = dp.Scene(mesh, cam, dp.PointLights([[2.0, 2.0, 3.0]]), 0.1)
            ids = {}

            def run(backend):
                ids[backend] = dp.rasterize(scene, backend=backend).face_id.block_until_ready()

            compiled = median_ms(lambda: run("compiled"), args.repeats)
            scatter = median_ms(lambda: run("jax"), args.repeats)
            x, y, w = cam.to_pixels(mesh.vertices)
            kernel = {
                n: jax.jit(
                    lambda x, y, w, near, n=n: _compiled.face_ids(
                        x, y, w, mesh.faces, near, width=size, height=size, perspective=True,
                        cull_backfaces=False, threads=n,
                    )
                )
                for n in (1, 2)
            }
            one, two = (median_ms(lambda k=k: k(x, y, w, cam.near).block_until_ready(), args.repeats)
                        for k in (kernel[1], kernel[2]))
            window = _default_window(scene)
            vis = jax.jit(lambda s: _visibility(s, window, _chunk_size(s, window), False))
            scatter_vis = median_ms(lambda: vis(scene).block_until_ready(), args.repeats)
            differ = int(np.sum(np.asarray(ids["compiled"]) != np.asarray(ids["jax"])))
            print(f"{name:>12} {size:>5} {compiled:>8.2f} {scatter:>8.2f} {scatter / compiled:>6.1f}   "
                  f"{scatter_vis:>8.2f} {one:>7.2f} {two:>7.2f} {scatter_vis / min(one, two):>6.1f} {one / two:>5.2f} "
                  f"{differ:>10}")


if __name__ == "__main__":
    main()
