"""Times `_fragments` (the differentiable half of `rasterize`) against the per-pixel formula it
replaced, and `rasterize` in all, in one process.

    PYTHONPATH=. python benchmarks/fragments.py [--repeats N] [--sizes 256 512 1024]

(`PYTHONPATH=.` so that this checkout's diffphong is timed, not an installed one.)

Float32 scenes as in benchmarks/raster_kernel.py (icosphere-3, icosphere-5, the Stanford bunny
where ../shared/meshes has it), the compiled visibility backend, warm calls. Two clocks: wall
time and process CPU time (all threads), medians; on a shared machine the CPU time is the
steadier of the two. `old` is the pre-change formula (a copy of tests' `_reference_fragments`).
"""

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp

import diffphong as dp
from diffphong import _raster

from raster_kernel import meshes


def _old_fragments(scene, face_id):
    camera, mesh = scene.camera, scene.mesh
    covered = face_id >= 0
    tri = mesh.faces[jnp.maximum(face_id, 0)]
    x, y, w = camera.to_pixels(mesh.vertices)
    x, y, w = x[tri], y[tri], w[tri]
    px, py = _raster.pixel_centres(camera, x.dtype)
    xn, yn = jnp.roll(x, -1, axis=-1), jnp.roll(y, -1, axis=-1)
    edge = (xn - x) * (py[..., None] - y) - (yn - y) * (px[..., None] - x)
    lam = jnp.roll(edge, -1, axis=-1)
    total = jnp.sum(lam, axis=-1, keepdims=True)
    lam = jnp.where(covered[..., None], lam / jnp.where(covered[..., None], total, 1), 0)
    q = lam / jnp.where(covered[..., None], w, 1)
    qsum = jnp.sum(q, axis=-1, keepdims=True)
    bary = jnp.where(covered[..., None], q / jnp.where(covered[..., None], qsum, 1), 0)
    depth = jnp.where(covered, 1 / jnp.where(covered, qsum[..., 0], 1), jnp.inf)
    return dp.Fragments(face_id=face_id, bary=bary, bary_screen=lam, depth=depth)


def medians(fn, repeats):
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
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    args = parser.parse_args()
    print(f"jax {jax.__version__}, {os.cpu_count()} CPUs, median of {args.repeats} warm calls (ms, wall / cpu), float32")
    print(f"{'scene':>12} {'size':>5} {'old frag':>13} {'new frag':>13} {'ratio':>11} {'rasterize':>13} {'max |diff|':>10}")
    old, new = jax.jit(_old_fragments), jax.jit(_raster._fragments)
    for name, mesh in meshes():
        for size in args.sizes:
            cam = dp.Camera.look_at((0.6, 1.0, 2.8), (0.0, 0.0, 0.0), fov_y=50.0, width=size, height=size)
            scene = dp.Scene(mesh, jax.tree.map(lambda a: a.astype(jnp.float32), cam), dp.PointLights([[2.0, 2.0, 3.0]]), 0.1)
            face_id = dp.rasterize(scene, backend="compiled").face_id
            t_old = medians(lambda: old(scene, face_id), args.repeats)
            t_new = medians(lambda: new(scene, face_id), args.repeats)
            t_all = medians(lambda: dp.rasterize(scene, backend="compiled"), args.repeats)
            a, b = old(scene, face_id), new(scene, face_id)
            diff = max(float(jnp.max(jnp.abs(getattr(a, f) - getattr(b, f)))) for f in ("bary", "bary_screen"))
            print(f"{name:>12} {size:>5} {t_old[0]:>6.1f}/{t_old[1]:<6.1f} {t_new[0]:>6.1f}/{t_new[1]:<6.1f} "
                  f"{t_old[0] / t_new[0]:>5.1f}/{t_old[1] / t_new[1]:<5.1f} {t_all[0]:>6.1f}/{t_all[1]:<6.1f} {diff:>10.1e}",
                  flush=True)


if __name__ == "__main__":
    main()
