"""`python -m benchmarks stability`: where the methods fail, measured; writes docs/stability.md and its charts.

Eight studies, each pinned by a test (named in the report): the basin of convergence of every
solver, no highlight / rs = 0, ambient-diffuse confounding, Gouraud on coarse meshes, float32
against float64, noise and interval calibration, LDR saturation and Phong/Blinn mismatch; then
where albedo-map fits fail (too few views, values the prior decides, grazing texels, a texture
finer than the view; tests/test_albedo.py pins the map fit itself), and a pointer to the verdict's
calibration (`benchmarks.verdict_calibration`).
`--charts` redraws the charts from an output folder's stability.csv alone, fitting nothing.
"""

import argparse
import csv
import pathlib
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "meshes"
TRUTH = dict(ra=0.25, rd=0.6, rs=0.45, h=25.0)
SOLVERS = ("lm", "optimistix-lm", "dogleg", "gauss-newton", "bfgs", "varpro")
STATUS = ("converged", "wrong minimum", "failed")  # a basin cell's, in stability.csv


def _scene(mesh, size, eye=(0.6, 1.0, 2.8), lights=None):
    import diffphong as dp

    cam = dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=50.0, width=size, height=size)
    pos, inten = lights or ([[2.0, 2.0, 3.0], [-3.0, 0.7, 1.3]], [[1.0, 0.85, 0.7], [0.25, 0.35, 0.6]])
    return dp.Scene(mesh, cam, dp.PointLights(np.array(pos), np.array(inten)), (0.15, 0.15, 0.2))


def _err(params: dict, truth: dict) -> float:
    return max(abs(params[k] - v) / abs(v) for k, v in truth.items() if k in params)


def _meshes(quick: bool):
    import diffphong as dp

    out = [("sphere", dp.load_mesh(ROOT / "data" / "meshes" / "sphere.obj"))]
    if not quick and (SHARED / "spot.obj").exists():
        out.append(("spot", dp.load_mesh(SHARED / "spot.obj").normalized()))
    return out


def basin(quick: bool, rows: list, report: list, charts):
    import diffphong as dp
    import fitting

    n = 5 if quick else 9
    grids = {"rs x h": (np.geomspace(0.01, 3.0, n), np.geomspace(1.0, 1000.0, n)),
             "ra x rd": (np.geomspace(0.01, 3.0, n), np.geomspace(0.01, 3.0, n))}
    size = 32 if quick else 48
    table = []
    for mesh_name, mesh in _meshes(quick):
        scene = _scene(mesh, size)
        target = np.asarray(dp.render(scene, dp.Material(**TRUTH)))
        for grid_name, (xs, ys) in grids.items():
            for solver in SOLVERS:
                status = np.zeros((n, n), int)  # 0 converged, 1 wrong minimum, 2 failed
                for i, y in enumerate(ys):
                    for j, x in enumerate(xs):
                        init = dict(ra=0.5, rd=0.5, rs=x, h=y) if grid_name == "rs x h" else dict(ra=x, rd=y, rs=0.5, h=10.0)
                        r = fitting.fit(target, scene, solver=solver, init=init, model="gray")
                        e = _err(r.params, TRUTH) if r.success else np.inf
                        status[i, j] = 0 if e < 1e-4 else (1 if r.success else 2)
                        rows.append(dict(study="basin", mesh=mesh_name, grid=grid_name, solver=solver, x=x, y=y,
                                         status=STATUS[status[i, j]], error=e))
                table.append((mesh_name, grid_name, solver, *(np.mean(status == s) for s in range(3))))
                charts.setdefault("basin", []).append((f"{mesh_name} {grid_name} {solver}", xs, ys, status))
    rng = np.random.default_rng(0)
    trials, ok = (20 if quick else 100), 0
    sphere = _meshes(True)[0][1]
    for _ in range(trials):
        theta, phi = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.7)
        eye = 3.0 * np.array([np.cos(phi) * np.sin(theta), np.sin(phi), np.cos(phi) * np.cos(theta)])
        scene = _scene(sphere, 32, eye=eye, lights=([eye + rng.normal(0, 1.2, 3), eye + rng.normal(0, 1.2, 3)], [1.0, 0.4]))
        truth = dict(ra=rng.uniform(0.1, 0.4), rd=rng.uniform(0.3, 0.8), rs=rng.uniform(0.2, 0.8), h=float(np.exp(rng.uniform(0, np.log(200)))))
        r = fitting.fit(np.asarray(dp.render(scene, dp.Material(**truth))), scene, model="gray")
        ok += r.success and _err(r.params, truth) < 1e-6
    report.append("## 1. Basin of convergence\n\nShare of a grid of starts (log-spaced, ra, rd = 0.5 for the rs x h grid; "
                  "rs = 0.5, h = 10 for the ra x rd grid) that converged to the truth (1e-4), stopped at a wrong "
                  "minimum, or failed; noise-free gray target, truth ra 0.25, rd 0.6, rs 0.45, h 25.\n\n"
                  "| mesh | grid | solver | converged | wrong minimum | failed |\n|---|---|---|---|---|---|")
    report += [f"| {m} | {g} | {s} | {a:.0%} | {b:.0%} | {c:.0%} |" for m, g, s, a, b, c in table]
    report.append(f"\nThe default (data-driven) start recovered {ok}/{trials} random sphere scenes to 1e-6 "
                  "(tests/test_stability.py::test_default_start_succeeds_on_random_scenes).\n\n![basins](stability-basin.png)\n")


def gouraud_bias(quick: bool, rows: list, report: list, charts):
    import trimesh

    import diffphong as dp
    import fitting

    truth = dict(ra=0.2, rd=0.6, rs=0.5, h=40.0)
    lines = ["## 4. Gouraud on coarse meshes\n\nTarget: Phong-shaded icospheres (the truth); fitted with Gouraud and with "
             "Phong shading. Relative error of h, and whether the fitter warned that the model, not the noise, "
             "dominates (tests/test_select.py::test_gouraud_mismatch_is_reported_and_auto_shading_fixes_it).\n",
             "| faces | gouraud: h error | warned | phong: h error | warned |", "|---|---|---|---|---|"]
    series = {"gouraud": [], "phong": []}
    faces = []
    for sub in range(0, 4 if quick else 6):
        ico = trimesh.creation.icosphere(subdivisions=sub)
        scene = _scene(dp.Mesh(ico.vertices, ico.faces), 48)
        target = np.asarray(dp.render(scene, dp.Material(**truth), shading="phong"))
        cells = []
        for shading in ("gouraud", "phong"):
            r = fitting.fit(target, scene, shading=shading, model="gray")
            e = abs(r.params["h"] - truth["h"]) / truth["h"]
            series[shading].append(max(e, 1e-16))
            cells += [f"{e:.2e}", "yes" if r.warnings else "no"]
            rows.append(dict(study="gouraud", faces=len(ico.faces), shading=shading, h_error=e, warned=bool(r.warnings)))
        faces.append(len(ico.faces))
        lines.append(f"| {len(ico.faces)} | " + " | ".join(cells) + " |")
    charts["gouraud"] = (faces, series)
    report += lines + ["\n![gouraud bias](stability-gouraud.png)\n"]


def precision(quick: bool, rows: list, report: list, charts):
    import jax
    import jax.numpy as jnp

    import diffphong as dp
    import fitting

    mesh = _meshes(True)[0][1]
    hs = [1.0, 10.0, 100.0, 1000.0] if quick else [1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0]
    series = {"float64": [], "float32": []}
    lines = ["## 5. Precision\n\nNoise-free targets, gray model, max relative parameter error "
             "(tests/test_fit.py::test_float32_fit).\n", "| h | float64 | float32 |", "|---|---|---|"]
    for h in hs:
        truth = dict(TRUTH, h=h)
        cells = []
        for name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
            scene = jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, _scene(mesh, 48))
            target = np.asarray(dp.render(scene, jax.tree.map(lambda x: x.astype(dtype), dp.Material(**truth))))
            r = fitting.fit(target, scene, model="gray")
            e = _err(r.params, truth) if r.success else np.inf
            series[name].append(max(e, 1e-17))
            cells.append(f"{e:.1e}" + ("" if r.success else " (failed)"))
            rows.append(dict(study="precision", h=h, dtype=name, error=e, success=r.success))
        lines.append(f"| {h:g} | " + " | ".join(cells) + " |")
    charts["precision"] = (hs, series)
    report += lines + ["\n![precision](stability-precision.png)\n"]


def noise(quick: bool, rows: list, report: list, charts):
    import diffphong as dp
    import fitting

    mesh = _meshes(True)[0][1]
    scene = _scene(mesh, 48)
    target = np.asarray(dp.render(scene, dp.Material(**TRUTH)))
    rng = np.random.default_rng(1)
    levels = [0.001, 0.01, 0.1] if quick else [0.001, 0.003, 0.01, 0.03, 0.1]
    trials = 5 if quick else 30
    lines = ["## 6. Noise and calibration\n\nGaussian noise, sigma relative to the peak; median of the max relative "
             f"error over {trials} trials and the coverage of the reported 95% intervals over all parameters "
             "(tests/test_fit.py::test_intervals_are_calibrated_per_parameter_over_a_thousand_fits).\n",
             "| noise | median max error | 95% coverage |", "|---|---|---|"]
    med, cov = [], []
    for level in levels:
        errors, hits, total = [], 0, 0
        for _ in range(trials):
            r = fitting.fit(target + level * target.max() * rng.standard_normal(target.shape), scene, model="gray")
            errors.append(_err(r.params, TRUTH))
            for k, v in TRUTH.items():
                hits += abs(r.params[k] - v) <= 1.96 * r.stderr[k]
                total += 1
        med.append(float(np.median(errors)))
        cov.append(hits / total)
        rows.append(dict(study="noise", noise=level, median_error=med[-1], coverage=cov[-1]))
        lines.append(f"| {level:g} | {med[-1]:.2e} | {cov[-1]:.0%} |")
    charts["noise"] = (levels, med, cov)
    report += lines + ["\n![noise](stability-noise.png)\n"]


def saturation(quick: bool, rows: list, report: list, charts):
    import diffphong as dp
    import fitting

    mesh = _meshes(True)[0][1]
    base = _scene(mesh, 48)
    lines = ["## 7. LDR saturation\n\nThe lights are made brighter until part of the object clips in an 8-bit PNG; "
             "fitted from the file (saturated pixels masked automatically) and from the same decoded pixels with no mask "
             "(tests/test_fit.py::test_saturated_ldr_target_is_recovered_with_the_automatic_mask).\n",
             "| light scale | saturated pixels | error, masked | error, not masked |", "|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for scale in [0.8, 1.2, 1.6, 2.4]:
            scene = dp.Scene(base.mesh, base.camera, dp.PointLights(base.lights.position, base.lights.intensity * scale), base.ambient)
            path = dp.write_image(pathlib.Path(tmp) / f"t{scale}.png", np.asarray(dp.render(scene, dp.Material(**TRUTH))))
            masked = fitting.fit(path, scene, model="gray")
            plain = fitting.fit(dp.read_image(path).astype(np.float64), scene, model="gray")
            e1, e2 = _err(masked.params, TRUTH), _err(plain.params, TRUTH)
            rows.append(dict(study="saturation", scale=scale, saturated=masked.masked_saturated, masked=e1, unmasked=e2))
            lines.append(f"| {scale} | {masked.masked_saturated} | {e1:.2e} | {e2:.2e} |")
    report += lines + ["\nBelow saturation both are limited by the 8-bit quantisation; above it, the unmasked fit is biased.\n"]


def mismatch(quick: bool, rows: list, report: list, charts):
    import diffphong as dp
    import fitting

    mesh = _meshes(True)[0][1]
    scene = _scene(mesh, 48)
    rng = np.random.default_rng(2)
    lines = ["## 8. Phong / Blinn mismatch\n\n1% noise. The bias when the specular form is wrong, and what "
             "`specular=\"auto\"` picks (tests/test_select.py::test_specular_form_is_selected).\n",
             "| target | fitted with | rs error | h error | warned | auto picks |", "|---|---|---|---|---|---|"]
    for truth_form in ("phong", "blinn"):
        t = np.asarray(dp.render(scene, dp.Material(**TRUTH), specular=truth_form))
        t = t + 0.01 * t.max() * rng.standard_normal(t.shape)
        auto = fitting.fit(t, scene, specular="auto", model="gray").options["specular"]
        for form in ("phong", "blinn"):
            r = fitting.fit(t, scene, specular=form, model="gray")
            es, eh = (abs(r.params[k] - TRUTH[k]) / TRUTH[k] for k in ("rs", "h"))
            rows.append(dict(study="mismatch", target=truth_form, fitted=form, rs_error=es, h_error=eh, auto=auto))
            lines.append(f"| {truth_form} | {form} | {es:.2e} | {eh:.2e} | {'yes' if r.warnings else 'no'} | {auto} |")
    report += lines + [""]


def identifiability(quick: bool, rows: list, report: list, charts):
    import diffphong as dp
    import fitting

    mesh = _meshes(True)[0][1]
    scene = _scene(mesh, 48)
    rng = np.random.default_rng(3)
    lines = ["## 2-3. No highlight, rs = 0, confounded ambient and diffuse\n\n"
             "(tests/test_fit.py::test_rs_zero_flags_h_not_identifiable, "
             "test_joint_views_pin_down_what_one_view_cannot, test_confounded_ambient_and_diffuse_are_flagged)\n",
             "| case | ra | rd | rs | h | condition number |", "|---|---|---|---|---|---|"]

    def cell(r, k):
        if k not in r.params:
            return "-"
        return f"{r.params[k]:.3g} ± {r.stderr[k]:.2g}" if r.identifiable[k] else f"{r.params[k]:.3g}: *{r.reasons[k]}*"

    t = np.asarray(dp.render(scene, dp.Material(0.25, 0.6, 0.0, 25.0)))
    cases = [("rs = 0, 1% noise", fitting.fit(t + 0.01 * t.max() * rng.standard_normal(t.shape), scene, model="gray"))]
    behind = _scene(mesh, 48, lights=([[0.0, 0.5, -3.0]], [1.0]))
    t = np.asarray(dp.render(behind, dp.Material(**TRUTH)))
    cases.append(("light behind: no highlight", fitting.fit(t + 0.002 * rng.standard_normal(t.shape), behind, model="gray")))
    v = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    plane = dp.Scene(dp.Mesh(v, np.array([[0, 1, 2], [0, 2, 3]])),
                     dp.Camera.orthographic((0, 0, 3), (0, 0, 0), ortho_height=3.0, width=24, height=24),
                     dp.PointLights([[0.0, 0.0, 1e6]], [1.0]), 0.2)
    t = np.asarray(dp.render(plane, dp.Material(0.3, 0.5)))
    cases.append(("plane, constant N.L (diffuse model)", fitting.fit(t + 0.001 * rng.standard_normal(t.shape), plane, model="diffuse")))
    for name, r in cases:
        lines.append(f"| {name} | " + " | ".join(cell(r, k) for k in ("ra", "rd", "rs", "h")) + f" | {r.condition_number:.3g} |")
        rows.append(dict(study="identifiability", case=name, **{f"id_{k}": v for k, v in r.identifiable.items()}))
    report += lines + [""]


def _charts(charts, out: pathlib.Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    if "basin" in charts:
        panels = charts["basin"]
        cols = min(len(SOLVERS), len(panels))  # a row per mesh and grid, a column per solver
        rows = -(-len(panels) // cols)
        fig, axes = plt.subplots(rows, cols, figsize=(2.2 * cols, 2.3 * rows), squeeze=False)
        cmap = ListedColormap(["#4c9a2a", "#e6b422", "#c0392b"])
        for ax, (title, xs, ys, status) in zip(axes.ravel(), panels):
            # Cells centred on the log-spaced starts, edges half a step away (in log).
            edges = [np.exp(np.concatenate([[1.5 * np.log(v[0]) - 0.5 * np.log(v[1])],
                                            (np.log(v[1:]) + np.log(v[:-1])) / 2,
                                            [1.5 * np.log(v[-1]) - 0.5 * np.log(v[-2])]])) for v in (xs, ys)]
            ax.pcolormesh(*edges, status, cmap=cmap, vmin=0, vmax=2)
            ax.set_xscale("log")
            ax.set_yscale("log")
            xname, yname = title.split()[1], title.split()[3]  # "<mesh> rs x h <solver>"
            ax.plot(TRUTH[xname], TRUTH[yname], "wx", ms=5, mew=1.5)
            ax.set_xlabel(f"start {xname}", fontsize=6, labelpad=1)
            ax.set_ylabel(f"start {yname}", fontsize=6, labelpad=1)
            ax.tick_params(labelsize=5, pad=1)
            ax.set_title(title, fontsize=6)
        fig.suptitle("starts of a gray fit (rs x h: ra = rd = 0.5; ra x rd: rs = 0.5, h = 10); green: converged,"
                     " yellow: wrong minimum, red: failed; x: the truth", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "stability-basin.png", dpi=100)
        plt.close(fig)
    if "gouraud" in charts:
        faces, series = charts["gouraud"]
        fig, ax = plt.subplots(figsize=(4.5, 3))
        for k, v in series.items():
            ax.loglog(faces, v, "o-", label=f"fitted with {k} shading")
        ax.set_xlabel("faces (icosphere)")
        ax.set_ylabel("relative error of h")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "stability-gouraud.png", dpi=90)
        plt.close(fig)
    if "precision" in charts:
        hs, series = charts["precision"]
        fig, ax = plt.subplots(figsize=(4.5, 3))
        for k, v in series.items():
            ax.loglog(hs, v, "o-", label=k)
        ax.set_xlabel("h")
        ax.set_ylabel("max relative error")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "stability-precision.png", dpi=90)
        plt.close(fig)
    if "noise" in charts:
        levels, med, cov = charts["noise"]
        fig, ax = plt.subplots(figsize=(4.5, 3))
        ax.loglog(levels, med, "o-", label="median max relative error")
        ax.set_xlabel("noise sigma / peak")
        ax.set_ylabel("median max relative error")
        ax2 = ax.twinx()
        ax2.semilogx(levels, cov, "s--", color="gray", label="95% coverage")
        ax2.set_ylim(0, 1.05)
        ax2.set_ylabel("coverage of the 95% intervals")
        ax.legend(fontsize=7, loc="center right")
        ax2.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        fig.savefig(out / "stability-noise.png", dpi=90)
        plt.close(fig)


def charts_from_csv(path: pathlib.Path) -> dict:
    """The charts' data, as the studies gave it to `_charts`, read back from their `stability.csv`:
    redrawing the charts needs no fit."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    charts: dict = {}
    panels: dict = {}
    for r in rows:
        if r["study"] == "basin":
            panels.setdefault(f"{r['mesh']} {r['grid']} {r['solver']}", []).append(r)
    for title, cells in panels.items():
        xs, ys = (sorted({float(c[k]) for c in cells}) for k in ("x", "y"))
        status = np.zeros((len(ys), len(xs)), int)
        for c in cells:
            status[ys.index(float(c["y"])), xs.index(float(c["x"]))] = STATUS.index(c["status"])
        charts.setdefault("basin", []).append((title, np.array(xs), np.array(ys), status))
    noise = [r for r in rows if r["study"] == "noise"]
    if noise:
        charts["noise"] = tuple([float(r[k]) for r in noise] for k in ("noise", "median_error", "coverage"))
    gouraud = [r for r in rows if r["study"] == "gouraud"]
    if gouraud:
        charts["gouraud"] = (list(dict.fromkeys(int(r["faces"]) for r in gouraud)),
                             {k: [max(float(r["h_error"]), 1e-16) for r in gouraud if r["shading"] == k]
                              for k in ("gouraud", "phong")})
    precision = [r for r in rows if r["study"] == "precision"]
    if precision:
        charts["precision"] = (list(dict.fromkeys(float(r["h"]) for r in precision)),
                               {k: [max(float(r["error"]), 1e-17) for r in precision if r["dtype"] == k]
                                for k in ("float64", "float32")})
    return charts


def wrong_model(quick, rows, report, charts):
    """What a fit says when the model is wrong: the verdict's calibration has its own benchmark."""
    report += ["## What a fit says when the model is wrong", "",
               "Every fit gets a verdict (`fitting._verdict`): `success=False`, `explained=False` and a message naming"
               " what to try where its residuals are structured beyond the noise and larger than the tolerance."
               " Its false alarms on correct fits of images from elsewhere (8-bit and compressed files, correlated"
               " noise, OpenGL, Mitsuba 3) and its detection of misfits are measured by `python -m"
               " benchmarks.verdict_calibration`, in [verdict-calibration.md](verdict-calibration.md).", ""]


def _texel_cosines(albedo, scenes) -> np.ndarray:
    """Per texel, the largest |N . E| (face normal, direction to the eye) over the covered pixels that read it
    (0 where none does): how squarely some view sees it."""
    from .albedo import reads

    out = np.zeros(albedo.size)
    for scene in scenes:
        _, face, bary, k, w = reads(albedo, scene)
        corners = np.asarray(scene.mesh.vertices)[np.asarray(scene.mesh.faces)[face]]  # (P, 3, 3)
        n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        e = np.asarray(scene.camera.eye) - np.einsum("pk,pkc->pc", bary, corners)
        cos = np.abs(np.sum(n * e, 1)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(e, axis=1))
        np.maximum.at(out, k[w > 0], np.broadcast_to(cos, k.shape)[w > 0])
    return out


def albedo_maps(quick: bool, rows: list, report: list, charts):
    """Where albedo-map fits fail: too few views, values the prior decides, grazing texels, a texture finer than the view."""
    import diffphong as dp
    import fitting

    from .albedo import _mesh_and_uv, _texture, _touched, _views

    if not (SHARED / "spot.obj").exists():
        report += ["## 9. Albedo maps\n\nSkipped: ../shared/meshes/spot.obj is not here.\n"]
        return
    mesh, uv = _mesh_and_uv("spot.obj")
    ra, rs, h = 0.2, 0.4, 25.0
    seeds = 3 if quick else 10
    albedo = dp.Albedo.texture(_texture(64), uv)
    template = albedo.with_values(np.full((albedo.size, 3), 0.5))
    truth = np.asarray(albedo.values)
    lines = ["## 9. Albedo maps: where map fits fail\n\nSpot with its own UVs, a 64² checkerboard-plus-gradient texture, "
             f"Phong shading, views at 128² around it, 1% noise, {seeds} seeds; `fit(albedo=template)` "
             "(tests/test_albedo.py pins recovery, masking and coverage on the sphere).\n",
             "| views | texels read | determined | 95% coverage | median absolute error | h error | successes |",
             "|---|---|---|---|---|---|---|"]
    pooled = []  # (stderr, error, cosine) of every determined texel of the one-view fits
    for count in (1, 2, 3):
        scenes = _views(mesh, 128, count)
        clean = [np.asarray(dp.render(s, dp.Material(ra, albedo, rs, h))) for s in scenes]
        touched, cosines = _touched(albedo, scenes), _texel_cosines(albedo, scenes)
        det, inside, total, errors, h_err, ok = 0, 0, 0, [], [], 0
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            targets = [c + rng.normal(0, 0.01 * c.max(), c.shape) for c in clean]
            r = fitting.fit(targets, scenes, shading="phong", specular="phong", albedo=template)
            ok += r.success
            d = r.albedo_determined
            e = np.abs(np.asarray(r.albedo.values) - truth)[d]
            se = r.albedo_stderr[d]
            det += int(d.sum())
            inside, total = inside + int(np.sum(e <= 1.96 * se)), total + e.size
            errors.append(np.median(e))
            h_err.append(abs(r.params["h"] - h) / h)
            if count == 1:  # one row per determined value (texel and channel)
                pooled.append(np.stack([se.ravel(), e.ravel(), np.repeat(cosines[d], 3)], 1))
        row = dict(study="albedo-views", views=count, touched=int(touched.sum()), determined=det / seeds,
                   coverage=inside / max(total, 1), median_error=float(np.median(errors)), h_error=float(np.median(h_err)),
                   successes=ok, fits=seeds)
        rows.append(row)
        lines.append(f"| {count} | {row['touched']} | {row['determined']:.0f} | {row['coverage']:.3f} |"
                     f" {row['median_error']:.2e} | {row['h_error']:.1e} | {ok} of {seeds} |")
    lines += ["", "One view leaves the texels it sees only at the rim or beside unseen ones undetermined (reported, NaN);"
              " more views fill them in. Per texel of the one-view fits, by its standard error (the posterior's"
              " deviation over the prior's, 1: past 0.71 a texel is not determined) and by how squarely a view sees"
              " it (cos: the largest |N·E| of the pixels reading it, N the face's normal, E the direction to the eye):", "",
              "| values (texel and channel) | count | median standard error | 95% coverage | median error |",
              "|---|---|---|---|---|"]
    pooled = np.concatenate(pooled)
    for label, keep in (("standard error < 0.01", pooled[:, 0] < 0.01),
                        ("0.01-0.1", (pooled[:, 0] >= 0.01) & (pooled[:, 0] < 0.1)),
                        ("0.1-0.71 (the prior decides much)", pooled[:, 0] >= 0.1),
                        ("seen squarely, cos > 0.5", pooled[:, 2] > 0.5),
                        ("obliquely, cos 0.2-0.5", (pooled[:, 2] > 0.2) & (pooled[:, 2] <= 0.5)),
                        ("at grazing angles, cos < 0.2", pooled[:, 2] <= 0.2)):
        sub = pooled[keep]
        cov = float(np.mean(sub[:, 1] <= 1.96 * sub[:, 0])) if len(sub) else float("nan")
        med = (float(np.median(sub[:, 0])), float(np.median(sub[:, 1]))) if len(sub) else (float("nan"),) * 2
        rows.append(dict(study="albedo-texels", texels=label, count=len(sub), stderr=med[0], coverage=cov, median_error=med[1]))
        lines.append(f"| {label} | {len(sub)} | {med[0]:.2g} | {cov:.3f} | {med[1]:.2g} |")
    lines += ["", "A texture finer than the view: a 256² texture, one view, noise-free, the view's size varied "
              "(texels a pixel reads beside others it reads too are told apart only through the pixels' bilinear weights):", "",
              "| view | texels read | determined | success | h error | median texel error | within 1e-6 | within 3 SE |",
              "|---|---|---|---|---|---|---|---|"]
    fine = dp.Albedo.texture(_texture(256), uv)
    for size in ((64, 128) if quick else (64, 128, 256, 512)):
        scene = _views(mesh, size, 1)[0]
        target = np.asarray(dp.render(scene, dp.Material(ra, fine, rs, h)))
        r = fitting.fit(target, scene, shading="phong", specular="phong", albedo=fine.with_values(np.full((fine.size, 3), 0.5)))
        d = r.albedo_determined
        absolute = np.abs(np.asarray(r.albedo.values) - np.asarray(fine.values))[d]
        e = (absolute / np.asarray(fine.values)[d]).max(1)
        row = dict(study="albedo-fine", size=size, touched=int(_touched(fine, [scene]).sum()), determined=int(d.sum()),
                   success=r.success, h_error=abs(r.params["h"] - h) / h, median_error=float(np.median(e)),
                   within=float(np.mean(e <= 1e-6)), within_3se=float(np.mean(absolute <= 3 * r.albedo_stderr[d])))
        rows.append(row)
        lines.append(f"| {size}² | {row['touched']} | {row['determined']} | {'yes' if r.success else 'no'} |"
                     f" {row['h_error']:.1e} | {row['median_error']:.1e} | {row['within']:.3f} | {row['within_3se']:.3f} |")
    report += lines + ["", FINE_NOTE, ""]


FINE_NOTE = ("Where a view has fewer pixels than the texture has texels, the image can be explained (a success) while h"
             " and the texels are off by far more than in the rows of finer views: the standard errors carry it (the last"
             " column), the verdict cannot. Fit such a texture from more or larger views, or a coarser texture.")

STUDIES = (basin, identifiability, gouraud_bias, precision, noise, saturation, mismatch, wrong_model, albedo_maps)


def run(out: pathlib.Path, quick: bool) -> pathlib.Path:
    import jax

    jax.config.update("jax_enable_x64", True)
    out.mkdir(parents=True, exist_ok=True)
    rows, report, charts = [], [], {}
    start = time.perf_counter()
    for study in STUDIES:
        t = time.perf_counter()
        study(quick, rows, report, charts)
        print(f"{study.__name__}: {time.perf_counter() - t:.1f} s", flush=True)
    _charts(charts, out)
    keys = sorted({k for r in rows for k in r})
    with open(out / "stability.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    head = ["# Where methods fail: stability of the fit", "",
            f"Made by `python -m benchmarks stability{' --quick' if quick else ''}` in {time.perf_counter() - start:.0f} s "
            "(float64 unless stated; sphere = data/meshes/sphere.obj, Spot from ../shared/meshes; 2 coloured lights). "
            "Raw numbers: stability.csv.", ""]
    path = out / "stability.md"
    path.write_text("\n".join(head + report) + "\n")
    return path


CHARTS = ("stability-basin.png", "stability-gouraud.png", "stability-precision.png", "stability-noise.png")
OUTPUTS = ("stability.md", "stability.csv") + CHARTS


def main(args: argparse.Namespace) -> int:
    if getattr(args, "charts", False):
        _charts(charts_from_csv(args.out / "stability.csv"), args.out)
        print(f"redrew {', '.join(CHARTS)} in {args.out} from its stability.csv")
        return 0
    print(f"wrote {run(args.out, args.quick)}")
    return 0
