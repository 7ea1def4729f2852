"""Shading and the fitter's model image: the structure-of-arrays lighting module against the old code.

    python benchmarks/shading_soa.py [--quick]

"Before" is the implementation at the merge base with `main` (its `diffphong/_shading.py` and
`fitting/` package, extracted into a temporary directory and imported under other names);
"after" is the working tree. Both run in this process on the same fragments and scenes;
every time is a warm median. Plain prints, not a test.
"""

import argparse
import pathlib
import re
import subprocess
import sys
import tempfile
import time
from functools import partial

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import diffphong as dp  # noqa: E402
import fitting  # noqa: E402

BUNNY = REPO.parent / "shared" / "meshes" / "stanford-bunny.obj"
LIGHTS = ([[2.0, 2.0, 3.0], [-3.0, 1.0, 1.0]], [[0.8, 0.7, 0.6], [0.3, 0.35, 0.5]])


def _git(*args) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True, text=True).stdout


def load_old():
    """The old `_shading` module and `fitting` package, as `old_shading` and `old_fitting`."""
    base = _git("merge-base", "HEAD", "main").strip()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="old-diffphong-"))
    src = _git("show", f"{base}:diffphong/_shading.py")
    src = re.sub(r"from \.(_\w+) import", r"from diffphong.\1 import", src)
    (tmp / "old_shading.py").write_text(src)
    (tmp / "old_fitting").mkdir()
    for name in _git("ls-tree", "--name-only", f"{base}:fitting").split():
        text = _git("show", f"{base}:fitting/{name}")
        text = text.replace("diffphong._shading", "old_shading").replace("from fitting", "from old_fitting")
        (tmp / "old_fitting" / name).write_text(text)
    sys.path.insert(0, str(tmp))
    import old_fitting._model as old_model
    import old_fitting._problem as old_problem
    import old_shading

    return base, old_shading, old_model, old_problem


def median_time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def scene_at(mesh, size: int, dtype):
    f = lambda x: np.asarray(x, dtype)  # noqa: E731
    camera = dp.Camera(f((0.3, 0.5, 2.8)), f((0, 0, 0)), f((0, 1, 0)), f(45.0), size, size)
    return dp.Scene(mesh, camera, dp.PointLights(f(LIGHTS[0]), f(LIGHTS[1])), f(0.1))


def meshes(dtype):
    ico = trimesh.creation.icosphere(subdivisions=5)
    yield "icosphere-5", dp.Mesh(np.asarray(ico.vertices, dtype), ico.faces)
    if BUNNY.exists():
        m = dp.load_mesh(BUNNY).normalized()
        yield "bunny", dp.Mesh(np.asarray(m.vertices, dtype), np.asarray(m.faces), np.asarray(m.vertex_normals, dtype))


def bench_shade(old_shading, sizes, repeats):
    f32 = np.float32
    material = dp.Material(f32(0.2), np.asarray((0.6, 0.5, 0.3), f32), f32(0.4), f32(30.0))
    print("shade only (fragments precomputed), float32, 2 lights, Phong specular; warm medians in ms")
    print(f"{'mesh':12s} {'size':>5s} {'shading':8s} {'before':>8s} {'after':>8s} {'ratio':>6s} {'max |diff|':>10s}")
    for name, mesh in meshes(f32):
        for size in sizes:
            scene = scene_at(mesh, size, f32)
            frags = jax.block_until_ready(dp.rasterize(scene))
            for shading in dp.SHADINGS:
                before = partial(old_shading.shade, frags, scene, material, shading=shading)
                after = partial(dp.shade, frags, scene, material, shading=shading)
                diff = float(jnp.max(jnp.abs(before() - after())))
                tb, ta = median_time(before, repeats), median_time(after, repeats)
                print(f"{name:12s} {size:5d} {shading:8s} {tb * 1e3:8.2f} {ta * 1e3:8.2f} {tb / ta:6.2f} {diff:10.2e}")


def bench_fit(old_model, old_problem, repeats, fit_repeats, size=256, dtype=np.float64):
    ico = trimesh.creation.icosphere(subdivisions=3)
    mesh = dp.Mesh(np.asarray(ico.vertices, dtype), ico.faces)
    scene = scene_at(mesh, size, dtype)
    truth = dp.Material(0.25, 0.6, 0.45, 25.0)
    target = np.asarray(dp.render(scene, truth))
    kw = dict(shading="phong", specular="phong", interpolation="perspective", two_sided=False, mask=None, weights=None)
    theta = jnp.asarray([0.25, 0.6, 0.45, 25.0], dtype)
    print(f"\nfitter, icosphere-3 {size}x{size}, gray model, Phong shading, 2 lights, {np.dtype(dtype).name}; warm medians in ms")
    print(f"{'evaluation':40s} {'before':>8s} {'after':>8s} {'ratio':>6s} {'max |diff|':>10s}")
    fns = {}
    for label, mod in (("before", old_model), ("after", sys.modules["fitting._model"])):
        problem = (old_problem if label == "before" else sys.modules["fitting._problem"]).build_problem(target, scene, **kw)
        mdl = mod.get_model("gray")
        sqrt_w, tgt = jnp.sqrt(problem.weight), problem.target

        def residual(th, terms, mod=mod, mdl=mdl, sqrt_w=sqrt_w, tgt=tgt):
            return (sqrt_w * (mod.predict(mdl, terms, th) - tgt)).reshape(-1)

        pred = jax.jit(lambda th, terms, mod=mod, mdl=mdl: mod.predict(mdl, terms, th))
        both = jax.jit(lambda th, terms, residual=residual: (residual(th, terms), jax.jacfwd(residual)(th, terms)))
        fns[label] = dict(predict=partial(pred, theta, problem.terms), jac=partial(both, theta, problem.terms), rows=problem.rows)
    results = {label: {"rows": f["rows"]} for label, f in fns.items()}
    for key in ("predict", "jac"):
        times = {label: [] for label in fns}
        for label in fns:
            jax.block_until_ready(fns[label][key]())
        for _ in range(repeats):  # interleaved, as above
            for label in fns:
                t = time.perf_counter()
                jax.block_until_ready(fns[label][key]())
                times[label].append(time.perf_counter() - t)
        for label in fns:
            out = fns[label][key]()
            results[label][key] = (float(np.median(times[label])), np.asarray(out if key == "predict" else out[1]))
    for key, label in (("predict", "predict (model image)"), ("jac", "residual + Jacobian (fwd)")):
        (tb, vb), (ta, va) = results["before"][key], results["after"][key]
        # The new model image may be laid out channel-major; compare values as sets of rows.
        va = va.T if va.shape != vb.shape and va.T.shape == vb.shape else va
        diff = float(np.max(np.abs(np.sort(vb, axis=None) - np.sort(va, axis=None))))
        print(f"{label:40s} {tb * 1e3:8.3f} {ta * 1e3:8.3f} {tb / ta:6.2f} {diff:10.2e}")
    print(f"rows: {results['before']['rows']} (after: {results['after']['rows']})")
    # The whole fit (LM from the default start): the solve, and the setup (raster + terms).
    import old_fitting._fit as old_fit

    fits = {"before": old_fit.fit, "after": fitting.fit}
    noisy = target + 0.01 * float(target.max()) * np.random.default_rng(0).standard_normal(target.shape)
    for name, tgt in (("noise-free", target), ("1% noise", noisy)):
        runs = {k: [] for k in fits}
        for _ in range(fit_repeats):
            for label, fit in fits.items():  # interleaved, so that load from other processes hits both alike
                runs[label].append(fit(tgt, scene, model="gray"))
        for key, label in (("run_seconds", "solve (LM)"), ("setup_seconds", "setup (raster + terms)")):
            tb, ta = (float(np.median([getattr(r, key) for r in runs[k][1:]])) for k in ("before", "after"))
            print(f"{'fit ' + name + ': ' + label:40s} {tb * 1e3:8.3f} {ta * 1e3:8.3f} {tb / ta:6.2f}")
        rb, ra = runs["before"][-1], runs["after"][-1]
        loss = lambda r: float(r.loss)  # noqa: E731
        print(f"  steps {rb.num_steps} / {ra.num_steps}; final loss {loss(rb):.3e} / {loss(ra):.3e}; "
              f"max |param diff| {max(abs(rb.params[k] - ra.params[k]) for k in rb.params):.2e}")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="512 only, fewer repeats")
    parser.add_argument("--only", choices=["shade", "fit"], default=None)
    args = parser.parse_args()
    base, old_shading, old_model, old_problem = load_old()
    print(f"before: {base[:10]} (merge base with main); after: working tree; jax {jax.__version__}, {jax.devices()[0].platform}")
    repeats = 5 if args.quick else 11
    if args.only in (None, "shade"):
        bench_shade(old_shading, (512,) if args.quick else (512, 1024), repeats)
    if args.only in (None, "fit"):
        bench_fit(old_model, old_problem, 21 if args.quick else 101, 4 if args.quick else 8)


if __name__ == "__main__":
    main()
