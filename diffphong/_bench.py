"""`diffphong bench render`: median render times on this machine (a first step of the benchmark).

Prints, per mesh and resolution, the compile time of the first call and the median (min-max)
of repeated calls of `rasterize` and `render` (gouraud and phong). No peers yet: the OpenGL
comparison, fit benchmarks and charts are the benchmark issue's.
"""

import argparse
import pathlib
import time

import numpy as np

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "meshes"


def _time(fn, repeats: int):
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return first, np.median(times), min(times), max(times)


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=["render"], help="what to measure")
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repeats")


def _meshes(quick: bool):
    import trimesh

    from ._mesh import Mesh, load_mesh

    for sub in (3, 5) if quick else (3, 5, 7):
        tm = trimesh.creation.icosphere(subdivisions=sub)
        yield f"icosphere-{sub}", Mesh(tm.vertices, tm.faces)
    bunny = SHARED / "stanford-bunny.obj"
    if bunny.exists():
        yield "stanford-bunny", load_mesh(bunny).normalized()
    else:
        print(f"(skipping the bunny: {bunny} not present)")


def _run(args: argparse.Namespace) -> int:
    import jax

    from ._camera import Camera
    from ._raster import rasterize
    from ._scene import Material, PointLights, Scene
    from ._shading import render

    repeats = 3 if args.quick else 10
    sizes = (256,) if args.quick else (128, 256, 512, 1024)
    lights = PointLights([[2.0, 2.0, 3.0], [-3.0, 1.0, 1.0]], [[1.0, 0.9, 0.8], [0.3, 0.35, 0.5]])
    material = Material(0.2, (0.7, 0.5, 0.3), 0.5, 30.0)
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; times in ms, median (min-max) of {repeats}")
    print(f"{'mesh':>16} {'faces':>8} {'size':>5} {'what':>9} {'compile':>9} {'median':>9} {'min-max':>17}")
    for name, mesh in _meshes(args.quick):
        for size in sizes:
            scene = Scene(mesh, Camera.look_at((0.3, 0.5, 2.8), (0, 0, 0), fov_y=45.0, width=size, height=size), lights, 0.1)
            cases = {
                "raster": lambda: rasterize(scene).face_id.block_until_ready(),
                "gouraud": lambda: render(scene, material, shading="gouraud").block_until_ready(),
                "phong": lambda: render(scene, material, shading="phong").block_until_ready(),
            }
            for what, fn in cases.items():
                first, med, lo, hi = _time(fn, repeats)
                print(f"{name:>16} {mesh.num_faces:>8} {size:>5} {what:>9} {1e3 * first:9.0f} {1e3 * med:9.1f}"
                      f" {1e3 * lo:8.1f}-{1e3 * hi:<8.1f}", flush=True)
    return 0
