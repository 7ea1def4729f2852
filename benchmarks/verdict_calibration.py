"""Calibrates the goodness-of-fit verdict (fitting._verdict): plain prints, no files.

1. False alarms: every catalog problem (tests/helpers.py) fitted with its own model, shading
   and specular form, at 0-5% Gaussian noise (sigma relative to the peak), float64 and float32.
2. Misfits, noise-free and at 1%: a wrong scene (light moved), a Phong highlight fitted with
   Blinn, a coarse-mesh Gouraud target fitted with Phong shading, an RGB target fitted gray.

    python benchmarks/verdict_calibration.py [--seeds 3]
"""

import argparse
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # this checkout's packages and the catalog

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

import diffphong as dp  # noqa: E402
import fitting  # noqa: E402

from helpers import CATALOG, case_scene, case_truth, load_case_mesh  # noqa: E402

NOISE = (0.0, 0.001, 0.01, 0.03, 0.05)


def to32(tree):
    return jax.tree.map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def noisy(t, level, seed, dtype):
    t = np.asarray(t, np.float64)
    return (t + level * t.max() * np.random.default_rng(seed).standard_normal(t.shape)).astype(dtype)


def fit(target, scene, dtype, **kw):
    if dtype == np.float32:
        scene = to32(scene)
    return fitting.fit(np.asarray(target, dtype), scene, **kw)


def false_alarms(seeds: int, out: list | None = None):
    """Print (and append to `out`) the false-alarm rate on the catalog per dtype and noise level."""
    print("1. exact-model targets (the catalog): flagged = explained is False")
    print(f"{'dtype':>8} {'noise':>6} {'fits':>5} {'flagged':>8} {'max structure':>14} {'median':>8}")
    for dtype in (np.float64, np.float32):
        for level in NOISE:
            stats, flagged, n = [], 0, 0
            for case in CATALOG:
                mesh = load_case_mesh(case)
                if mesh is None:
                    continue
                scene = case_scene(case, mesh)
                clean = dp.render(scene, dp.Material(**case_truth(case)), shading=case.shading, specular=case.specular)
                for seed in range(1 if level == 0 else seeds):
                    r = fit(noisy(clean, level, seed, dtype), scene, dtype, shading=case.shading,
                            specular=case.specular, model=case.model)
                    n += 1
                    flagged += r.explained is False
                    stats.append(r.structure)
            print(f"{np.dtype(dtype).name:>8} {level:6.3f} {n:5d} {flagged:8d} {np.nanmax(stats):14.3g} {np.nanmedian(stats):8.3g}")
            if out is not None:
                out.append(dict(study="verdict", case="exact model (catalog)", dtype=np.dtype(dtype).name, noise=level,
                                fits=n, flagged=flagged, structure_max=float(np.nanmax(stats))))


def _sphere_case():
    return next(c for c in CATALOG if c.mesh == "sphere.obj" and c.shading == "phong")


def misfits(seeds: int, out: list | None = None):
    """Print (and append to `out`) how often each misfit is flagged, noise-free and at 1%."""
    print("\n2. misfits: flagged = explained is False (success is then False)")
    print(f"{'misfit':>44} {'dtype':>8} {'noise':>6} {'fits':>5} {'flagged':>8} {'min structure':>14}")
    rows = []
    gray = dict(ra=0.25, rd=0.6, rs=0.45, h=25.0)
    # Wrong scene: the target's key light sits 0.5 away from where the fit puts it.
    for case in CATALOG[:4]:
        mesh = load_case_mesh(case)
        scene = case_scene(case, mesh)
        pos = np.asarray(scene.lights.position).copy()
        pos[0] += 0.5
        moved = dp.Scene(scene.mesh, scene.camera, dp.PointLights(pos, scene.lights.intensity), scene.ambient)
        target = dp.render(moved, dp.Material(**case_truth(case)), shading=case.shading, specular=case.specular)
        rows.append(("wrong scene (light moved 0.5)", target, scene,
                     dict(shading=case.shading, specular=case.specular, model=case.model)))
    # Phong highlight fitted with Blinn.
    for case in CATALOG:
        if case.specular != "phong" or load_case_mesh(case) is None:
            continue
        scene = case_scene(case, load_case_mesh(case))
        target = dp.render(scene, dp.Material(**case_truth(case)), shading=case.shading, specular="phong")
        rows.append(("phong highlight fitted with blinn", target, scene,
                     dict(shading=case.shading, specular="blinn", model=case.model)))
    # Coarse-mesh Gouraud target fitted with Phong shading.
    for sub in (1, 2):
        ico = trimesh.creation.icosphere(subdivisions=sub)
        case = _sphere_case()
        scene = case_scene(case, dp.Mesh(ico.vertices, ico.faces))
        target = dp.render(scene, dp.Material(**gray), shading="gouraud")
        rows.append((f"gouraud icosphere-{sub} fitted with phong", target, scene, dict(shading="phong", model="gray")))
    # RGB target fitted with the gray model.
    for case in CATALOG:
        if case.model != "rgb" or load_case_mesh(case) is None:
            continue
        scene = case_scene(case, load_case_mesh(case))
        target = dp.render(scene, dp.Material(**case_truth(case)), shading=case.shading, specular=case.specular)
        rows.append(("rgb target fitted gray", target, scene, dict(shading=case.shading, specular=case.specular, model="gray")))
    missed = []
    for label in dict.fromkeys(r[0] for r in rows):
        for dtype in (np.float64, np.float32):
            for level in (0.0, 0.01):
                flagged, n, stats = 0, 0, []
                for _, target, scene, kw in (r for r in rows if r[0] == label):
                    for seed in range(1 if level == 0 else seeds):
                        r = fit(noisy(target, level, seed, dtype), scene, dtype, **kw)
                        n += 1
                        flagged += r.explained is False
                        stats.append(r.structure)
                        if r.explained is not False:
                            missed.append(f"  missed: {label}, {np.dtype(dtype).name}, noise {level}, seed {seed}:"
                                          f" structure {r.structure:.3g}, rmse {r.noise_ratio:.3g} x noise {r.noise_sigma:.3g}")
                print(f"{label:>44} {np.dtype(dtype).name:>8} {level:6.3f} {n:5d} {flagged:8d} {np.nanmin(stats):14.3g}")
                if out is not None:
                    out.append(dict(study="verdict", case=label, dtype=np.dtype(dtype).name, noise=level, fits=n,
                                    flagged=flagged, structure_min=float(np.nanmin(stats))))
    print("\n".join(missed))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="noisy targets per problem and noise level")
    args = parser.parse_args()
    t0 = time.perf_counter()
    false_alarms(args.seeds)
    misfits(args.seeds)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
