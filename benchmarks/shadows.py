"""Cast shadows and falloff: what they cost in a render and in a fit (issue 25), beside Mitsuba 3.

    python -m benchmarks shadows [--repeats 11] [--out DIR | --docs] [--force]

Renders the Stanford bunny (from ../shared/meshes; an icosphere over a plane where it is absent)
standing on a plane, lit by two point lights with inverse-square falloff, at 512² and 1024²,
Gouraud and Phong shading, without and with `shadows=True` (float32, the default backend: the
compiled kernels on the CPU), and the same scene with Mitsuba 3's `direct` integrator (`scalar_rgb`,
one sample a pixel, two `point` emitters, a `diffuse` BSDF) where the `mitsuba` package imports.
Then fits (model "rgb", float64) of unshadowed targets without shadows in the model and of
shadowed ones with them, warm: the next fit of the same scene object with another target (a study;
the terms, visibility included, are computed once per scene), and a fit of a fresh scene object. Every time is the median of `--repeats` calls after a warm-up call. Writes `shadows.md`
and `shadows.csv` to the output folder.
"""

import argparse
import datetime
import itertools
import pathlib
import platform

import numpy as np

from ._common import add_output_options, median_seconds, output_folder, SHARED
from . import _mitsuba

OUTPUTS = ("shadows.md", "shadows.csv")
LIGHTS = ([[1.5, 3.0, 2.0], [-2.5, 2.0, 1.0]], [[9.0, 8.0, 7.0], [3.0, 3.5, 4.5]])
EYE, TARGET, FOV = (0.4, 1.2, 3.4), (0.0, -0.2, 0.0), 40.0


def _mesh(notes: list, name: str = "stanford-bunny"):
    """The shared mesh `name` (normalised) on a plane of two triangles, or an icosphere on it where it is absent."""
    import trimesh

    path = SHARED / f"{name}.obj"
    if path.exists():
        import diffphong as dp

        m = dp.load_mesh(path).normalized()
        body = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=False)
    else:
        notes.append(f"{path} is absent: an icosphere (subdivisions 5) stands in for it.")
        body, name = trimesh.creation.icosphere(subdivisions=5), "icosphere-5"
    return name, _mitsuba.on_plane(body)


def _scene(tm, size: int, dtype):
    import diffphong as dp

    mesh = dp.Mesh(np.asarray(tm.vertices, dtype), np.asarray(tm.faces))
    camera = dp.Camera.look_at(eye=np.asarray(EYE, dtype), target=np.asarray(TARGET, dtype), fov_y=FOV, width=size,
                               height=size)
    lights = dp.PointLights(np.asarray(LIGHTS[0], dtype), np.asarray(LIGHTS[1], dtype), np.asarray((0, 0, 1), dtype))
    return dp.Scene(mesh, camera, lights, np.asarray(0.05, dtype))


def _mitsuba_seconds(tm, size: int, repeats: int, folder: pathlib.Path):
    """Mitsuba's direct-lighting render of the scene, one sample a pixel (s), or None where it does not import."""
    try:
        import mitsuba as mi
    except ImportError:
        return None
    mi.set_variant("scalar_rgb")
    obj = folder / "shadows-mesh.obj"
    v, f = np.asarray(tm.vertices), np.asarray(tm.faces) + 1
    with open(obj, "w") as out:
        out.writelines(f"v {a:.9g} {b:.9g} {c:.9g}\n" for a, b, c in v)
        out.writelines(f"f {a} {b} {c}\n" for a, b, c in f)
    emitters = {f"light{i}": {"type": "point", "position": p, "intensity": {"type": "rgb", "value": c}}
                for i, (p, c) in enumerate(zip(*LIGHTS))}
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "fov": FOV, "fov_axis": "y",
                   "to_world": mi.ScalarTransform4f().look_at(origin=list(EYE), target=list(TARGET), up=[0, 1, 0]),
                   "sampler": {"type": "independent", "sample_count": 1},
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}}},
        "shape": {"type": "obj", "filename": str(obj), "bsdf": {"type": "diffuse"}},
        **emitters,
    })
    obj.unlink()
    return median_seconds(lambda: mi.render(scene, spp=1), max(1, repeats // 2))


PEER_MESHES = ("stanford-bunny", "spot", "teapot")
PEER_LIGHTS = (LIGHTS[0], (9.0, 4.0))  # scalar intensities: one rho for Mitsuba's diffuse BSDF
PEER_RHO, PEER_SIZE, PEER_SPP, PEER_SEEDS = 0.55, 128, 8, 16


def agreement(folder: pathlib.Path, notes: list) -> list[dict]:
    """Ours against Mitsuba's direct render (`benchmarks._mitsuba`) of each shared mesh on a plane, two point
    lights with inverse-square falloff: per-pixel agreement on the interior pixels, and rho fitted back from
    Mitsuba's image (model "diffuse", Phong shading, shadows; the fitter's own edge rule)."""
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        notes.append("Mitsuba 3 does not import here: no agreement rows.")
        return []
    import jax

    import diffphong as dp
    import fitting

    rows = []
    camera = dict(eye=EYE, target=TARGET, fov_y=FOV, size=PEER_SIZE)
    for wanted in PEER_MESHES:
        name, tm = _mesh(notes, wanted)
        if name != wanted:
            continue
        with jax.enable_x64(True):
            mesh = dp.Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))
            obj = folder / "agreement-mesh.obj"
            _mitsuba.write_obj(obj, mesh)
            samples = _mitsuba.runs(obj, camera, PEER_LIGHTS, PEER_RHO, PEER_SPP, PEER_SEEDS)
            obj.unlink()
            cam = dp.Camera.look_at(eye=EYE, target=TARGET, fov_y=FOV, width=PEER_SIZE, height=PEER_SIZE)
            scene = dp.Scene(mesh, cam, dp.PointLights(PEER_LIGHTS[0], PEER_LIGHTS[1], (0.0, 0.0, 1.0)), 0.0)
            stats = _mitsuba.compare(scene, PEER_RHO, samples)
            r = fitting.fit(stats["theirs"], scene, shading="phong", shadows=True, model="diffuse")
        rows.append(dict(bench="agreement", scene=name, faces=int(len(tm.faces)), size=PEER_SIZE,
                         spp=PEER_SPP * PEER_SEEDS, interior=stats["inner"], shadowed=stats["shadowed"],
                         noise=stats["noise"], within=stats["within"], success=r.success,
                         rho_error=abs(r.params["rd"] * np.pi / PEER_RHO - 1), message=r.message))
    return rows


def measure(repeats: int, folder: pathlib.Path, notes: list) -> list[dict]:
    import jax

    import diffphong as dp
    import fitting

    name, tm = _mesh(notes)
    material = dp.Material(0.2, (0.6, 0.5, 0.4), 0.3, 30.0)
    rows = []
    for size in (512, 1024):
        scene = _scene(tm, size, np.float32)
        for shading in ("gouraud", "phong"):
            base = dict(bench="render", scene=name, faces=int(len(tm.faces)), size=size, shading=shading)
            moved = _moved(scene)

            def call(shadows, new_lights=False):  # new lights each call: the kernel's grids built again
                return lambda: dp.render(next(moved) if new_lights else scene, material, shading=shading,  # noqa: B023
                                         shadows=shadows).block_until_ready()

            plain, lit, plain_new, lit_new = median_seconds(call(False), repeats, call(True), call(False, True),
                                                            call(True, True))
            rows.append(dict(base, method="diffphong", plain_s=plain, shadows_s=lit, ratio=lit / plain,
                             new_plain_s=plain_new, new_shadows_s=lit_new, new_ratio=lit_new / plain_new))
        mitsuba = _mitsuba_seconds(tm, size, repeats, folder)
        if mitsuba is not None:
            rows.append(dict(bench="render", scene=name, faces=int(len(tm.faces)), size=size, shading="-",
                             method="mitsuba direct 1 spp", shadows_s=mitsuba))
    with jax.enable_x64(True):
        scene = _scene(tm, 256, np.float64)
        others = (material, dp.Material(0.1, (0.3, 0.6, 0.2), 0.2, 12.0))
        for shading in ("gouraud", "phong"):
            # Each model's own targets: the same work but the shadows.
            targets = {sh: [np.asarray(dp.render(scene, m, shading=shading, shadows=sh)) for m in others]
                       for sh in (False, True)}
            turn = {sh: itertools.cycle(targets[sh]) for sh in (False, True)}

            def next_fit(sh):  # a study's next fit: the same scene object, another target (the terms reused)
                return lambda: fitting.fit(next(turn[sh]), scene, shading=shading, model="rgb", shadows=sh)  # noqa: B023

            def fresh_fit(sh):  # a fresh scene object: rasterization, visibility and terms again
                return lambda: fitting.fit(targets[sh][0], _fresh(scene), shading=shading, model="rgb", shadows=sh)  # noqa: B023

            # One after the other: interleaved, each would replace the other's terms (a fit keeps the last).
            same = {sh: median_seconds(next_fit(sh), repeats) for sh in (False, True)}
            fresh = dict(zip((False, True), median_seconds(fresh_fit(False), repeats, fresh_fit(True))))
            targets = targets[True]
            r = fitting.fit(targets[0], scene, shading=shading, model="rgb", shadows=True)
            rows.append(dict(bench="fit", scene=name, faces=int(len(tm.faces)), size=256, shading=shading,
                             method="fitting.fit rgb", plain_s=same[False], shadows_s=same[True],
                             ratio=same[True] / same[False], fresh_plain_s=fresh[False], fresh_shadows_s=fresh[True],
                             fresh_ratio=fresh[True] / fresh[False], success=r.success, h=r.params["h"]))
    return rows


def _moved(scene):
    """The scene with its lights moved by a further 1e-6 at each step: new lights for every render."""
    import diffphong as dp

    lights = scene.lights
    for k in itertools.count(1):
        shifted = dp.PointLights(lights.position + lights.position.dtype.type(1e-6 * k), lights.intensity,
                                 lights.attenuation)
        yield dp.Scene(scene.mesh, scene.camera, shifted, scene.ambient)


def _fresh(scene):
    """An equal scene as a new object: the fit computes its terms (rasterization, visibility) again."""
    import diffphong as dp

    return dp.Scene(scene.mesh, scene.camera, scene.lights, scene.ambient)


def _write(rows: list[dict], out: pathlib.Path, notes: list, repeats: int) -> None:
    import csv

    keys = sorted({k for r in rows for k in r})
    with open(out / "shadows.csv", "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(rows)
    ms = lambda s: f"{1e3 * s:.1f}" if s is not None else "-"  # noqa: E731
    lines = [f"# Cast shadows and falloff: cost (`python -m benchmarks shadows`, {datetime.date.today()})", "",
             f"Machine: {platform.processor() or platform.machine()}, {platform.system()}; medians of {repeats} calls after"
             " a warm-up. Scene: the mesh on a plane, two point lights with inverse-square falloff.", ""]
    lines += ["## Render (float32; ms)", "",
              "The same scene again (the kernel's grids of its mesh and lights reused), and new lights at each call",
              "(moved by 1e-6: the grids built again), the four kinds of call interleaved.", "",
              "| scene | faces | size | shading | no shadows | shadows | ratio | new lights: no shadows | shadows |"
              " ratio |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["bench"] == "render" and r["method"] == "diffphong":
            lines.append(f"| {r['scene']} | {r['faces']} | {r['size']}² | {r['shading']} | {ms(r['plain_s'])} |"
                         f" {ms(r['shadows_s'])} | {r['ratio']:.2f}x | {ms(r['new_plain_s'])} |"
                         f" {ms(r['new_shadows_s'])} | {r['new_ratio']:.2f}x |")
    for r in rows:
        if r["bench"] == "render" and r["method"] != "diffphong":
            lines.append(f"| {r['scene']} | {r['faces']} | {r['size']}² | Mitsuba 3 `direct`, 1 spp | - |"
                         f" {ms(r['shadows_s'])} | - | - | - | - |")
    lines += ["", "## Fit (float64, model rgb, 256², warm; each model's own targets; ms)", "",
              "The next fit of a study (the same scene object, another target: the terms, visibility included,",
              "computed once per scene), and a fit of a fresh scene object (rasterization, visibility and terms",
              "computed again).", "",
              "| shading | no shadows | shadows | ratio | fresh: no shadows | fresh: shadows | ratio | success, h |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["bench"] == "fit":
            lines.append(f"| {r['shading']} | {ms(r['plain_s'])} | {ms(r['shadows_s'])} | {r['ratio']:.2f}x |"
                         f" {ms(r['fresh_plain_s'])} | {ms(r['fresh_shadows_s'])} | {r['fresh_ratio']:.2f}x |"
                         f" {r['success']}, {r['h']:.6g} |")
    peer = [r for r in rows if r["bench"] == "agreement"]
    if peer:
        lines += ["", f"## Agreement with Mitsuba 3 (`direct`, `scalar_rgb`; {PEER_SIZE}², rho {PEER_RHO}, two point"
                  " lights rendered one at a time; ours: Phong shading, shadows, 4 x 4 samples a pixel)", "",
                  "Interior: covered pixels more than 2 from a silhouette, an occluding edge or a shadow edge. Within:"
                  " all three values within 3 of Mitsuba's standard errors (+1e-6) of its mean. rho: fitted back from"
                  " Mitsuba's mean image (model diffuse, shadows=True, the fitter's own edge rule).", "",
                  "| mesh | faces | Mitsuba samples a pixel | interior px | shadowed | Mitsuba's noise (median) |"
                  " within 3 SE | fit | rho error |", "|---|---|---|---|---|---|---|---|---|"]
        for r in peer:
            lines.append(f"| {r['scene']} | {r['faces']} | {r['spp']} | {r['interior']} | {r['shadowed']} |"
                         f" {r['noise']:.1e} | {100 * r['within']:.2f}% | {r['success']} | {r['rho_error']:.1e} |")
    lines += ["", *notes]
    (out / "shadows.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks shadows", description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=11)
    add_output_options(parser)
    args = parser.parse_args(argv)
    out = output_folder(args, OUTPUTS)
    out.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    rows = agreement(out, notes) + measure(args.repeats, out, notes)
    _write(rows, out, notes, args.repeats)
    print((out / "shadows.md").read_text())
    return 0
