"""Albedo maps fitted with the uniform ra, rs, h (`fit(albedo=...)`): recovery, speed, Adam, coverage.

`python -m benchmarks albedo [--docs] [--force] [--coverage N]` writes albedo.md and albedo.csv:

- **Self-consistency** (float64, noise-free, Phong shading, two lights): a checkerboard-plus-gradient
  texture on Spot (its own UVs, `diffphong.load_uv`; one view and three) and on the bunny (`spherical_uv`),
  at 512². Texels *touched* are those some counted pixel reads; *determined* as the fit defines it
  (posterior variance at most half the prior's). Reported: how many, their errors (median, 99th
  percentile, the share within 1e-6 relative) and the global ra, rs, h.
- **Speed**: warm medians over texture sizes 32²-512² (a 512² target) and target sizes 128²-512²
  (a 256² texture), Spot, one view; and the peak memory of a fresh process fitting a 512² texture to
  a 1024² view.
- **Adam** (optax) on the same residual (the fit's rows, the same parameters, h included), from the
  same start, until 99% of the determined texels are within 1e-4 relative, against the fit's time.
- **Coverage** of the determined texels' 95% intervals at 1% noise (the bundled sphere at 48², an 8x16
  texture, `--coverage` fits) and of ra, rs and h.
- **OpenGL-textured targets** (`benchmarks.gl`, fixed-function Gouraud with `GL_MODULATE`): Spot at 512² with
  a 256² texture and a small sphere, fitted back; errors on the interior texels.
- **The ladder** (`albedo=[parts, texture]`, default `model="auto"`) at 1% noise on Spot: `--ladder` seeded
  targets each of a uniform, a two-part and a textured material, and the rung each stops at.
"""

import argparse
import csv
import datetime
import pathlib
import platform
import time

import numpy as np

from ._common import add_output_options, median_seconds, output_folder, REPO

OUTPUTS = ("albedo.md", "albedo.csv")
MESHES = REPO.parent / "shared" / "meshes"
RA, RS, H = 0.2, 0.4, 25.0


def _texture(size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size] / size
    checker = np.where(((xx * 8).astype(int) + (yy * 8).astype(int)) % 2, 0.8, 0.3)
    return checker[..., None] * np.array([1.0, 0.8, 0.6]) + 0.15 * xx[..., None] * np.array([0.2, 0.5, 1.0])


def _views(mesh, size: int, count: int):
    import diffphong as dp

    v = np.asarray(mesh.vertices)
    c, ext = (v.min(0) + v.max(0)) / 2, np.ptp(v, 0).max()
    lights = dp.PointLights([c + np.array([1.5, 2, 2.5]) * ext, c + np.array([-2, 0.5, 1]) * ext],
                            [[1, .9, .8], [.3, .3, .35]])
    out = []
    for azimuth in np.linspace(0.6, 0.6 + 2 * np.pi, count, endpoint=False):
        eye = c + ext * 1.6 * np.array([np.sin(azimuth), 0.35, np.cos(azimuth)])
        out.append(dp.Scene(mesh, dp.Camera.look_at(eye=eye, target=c, fov_y=40, width=size, height=size), lights, 0.1))
    return out


def _mesh_and_uv(name: str):
    import diffphong as dp

    path = MESHES / name
    mesh = dp.load_mesh(path)
    if name == "spot.obj":
        return mesh, dp.load_uv(path, mesh)
    return mesh, dp.spherical_uv(mesh.vertices, mesh.faces)


def reads(albedo, scene) -> tuple:
    """What the covered pixels of one view read of a map: `(covered, face, bary, k, w)`, the coverage `(H, W)`,
    the covered pixels' faces `(P,)` and barycentrics `(P, 3)`, and the values they read with their weights
    `(J, P)` (`diffphong.lighting.albedo_weights`)."""
    import diffphong as dp
    from diffphong.lighting import albedo_weights

    fr = dp.rasterize(scene)
    covered = np.asarray(fr.mask)
    flat = covered.reshape(-1)
    face, bary = np.asarray(fr.face_id).reshape(-1)[flat], np.asarray(fr.bary).reshape(-1, 3)[flat]
    k, w = (np.asarray(x) for x in albedo_weights(albedo, scene.mesh.faces, face, bary.T))
    return covered, face, bary, k, w


def _touched(albedo, scenes) -> np.ndarray:
    """Which texels some covered pixel of some view reads."""
    out = np.zeros(albedo.size, bool)
    for s in scenes:
        *_, k, w = reads(albedo, s)
        out[k[w > 0]] = True
    return out


def _fit(targets, scenes, template):
    import fitting

    return fitting.fit(targets, scenes, shading="phong", specular="phong", albedo=template)


def recovery(size: int, texture: int, repeats: int) -> list[dict]:
    import diffphong as dp

    rows = []
    for name, count in (("spot.obj", 1), ("spot.obj", 3), ("stanford-bunny.obj", 1)):
        mesh, uv = _mesh_and_uv(name)
        albedo = dp.Albedo.texture(_texture(texture), uv)
        scenes = _views(mesh, size, count)
        material = dp.Material(RA, albedo, RS, H)
        targets = [np.asarray(dp.render(s, material)) for s in scenes]
        template = albedo.with_values(np.full((albedo.size, 3), 0.5))
        result = _fit(targets, scenes, template)
        seconds = median_seconds(lambda: _fit(targets, scenes, template), repeats)
        touched, det = _touched(albedo, scenes), result.albedo_determined
        error = np.abs(np.asarray(result.albedo.values) - np.asarray(albedo.values))[det] / np.asarray(albedo.values)[det]
        rows.append(dict(section="recovery", mesh=name.split(".")[0], views=count, size=size, texels=albedo.size,
                         touched=int(touched.sum()), determined=int(det.sum()),
                         median=float(np.median(error)), p99=float(np.quantile(error, 0.99)),
                         within=float(np.mean(np.max(error, axis=1) <= 1e-6)),
                         ra=abs(result.params["ra_r"] - RA) / RA, rs=abs(result.params["rs_r"] - RS) / RS,
                         h=abs(result.params["h"] - H) / H, seconds=seconds, success=result.success))
        print(rows[-1], flush=True)
    return rows


def speed(repeats: int) -> list[dict]:
    import diffphong as dp

    mesh, uv = _mesh_and_uv("spot.obj")
    rows = []
    for size, texture in [(512, t) for t in (32, 64, 128, 256, 512)] + [(s, 256) for s in (128, 256)]:
        albedo = dp.Albedo.texture(_texture(texture), uv)
        scenes = _views(mesh, size, 1)
        target = np.asarray(dp.render(scenes[0], dp.Material(RA, albedo, RS, H)))
        result = _fit(target, scenes[0], albedo)
        seconds = median_seconds(lambda: _fit(target, scenes[0], albedo), repeats)
        rows.append(dict(section="speed", size=size, texels=albedo.size, rows=result.num_residuals // 3,
                         determined=int(result.albedo_determined.sum()), seconds=seconds))
        print(rows[-1], flush=True)
    return rows


def adam(size: int, texture: int, max_seconds: float) -> dict:
    """optax.adam on the fit's own rows (`fitting._albedo`'s design), the same start, until 99% of the determined
    texels are within 1e-4 relative (or `max_seconds`)."""
    import jax
    import jax.numpy as jnp
    import optax

    import diffphong as dp
    from fitting import _albedo

    mesh, uv = _mesh_and_uv("spot.obj")
    albedo = dp.Albedo.texture(_texture(texture), uv)
    scene = _views(mesh, size, 1)[0]
    target = np.asarray(dp.render(scene, dp.Material(RA, albedo, RS, H)))
    template = albedo.with_values(np.full((albedo.size, 3), 0.5))
    captured = {}
    original = _albedo.Blocks

    class Capture(original):
        def __init__(self, rows, *args, **kwargs):
            captured.setdefault("rows", rows)
            super().__init__(rows, *args, **kwargs)

    _albedo.Blocks = Capture
    try:
        result = _fit(target, scene, template)
    finally:
        _albedo.Blocks = original
    fit_seconds = median_seconds(lambda: _fit(target, scene, template), 3)
    read = captured["rows"]["read"]  # the rows index the values they read, in order
    rows = {k: jnp.asarray(v) for k, v in captured["rows"].items() if k != "read"}
    det = result.albedo_determined[read]
    truth = np.asarray(albedo.values)[read][det]
    scale = float(np.max(target))  # the fit's units: target / a power of two near its peak
    scale = 2.0 ** np.round(np.log2(scale))

    def residual(p):
        ra, a, rs, log_h = p
        power = jnp.exp(jnp.exp(log_h) * rows["log"])
        spec = jnp.einsum("jcp,jp->cp", rows["coef"], power)
        image = rows["ambient"] * ra[:, None] + spec * rs[:, None]
        for j in range(rows["k"].shape[0]):
            image = image + rows["g"][j] * a[rows["k"][j]].T
        return jnp.sum(rows["w"] * (image - rows["y"]) ** 2)

    p = (jnp.zeros(3), jnp.full((int(read.sum()), 3), 0.5 / scale), jnp.zeros(3), jnp.log(jnp.asarray(10.0)))
    opt = optax.adam(1e-3)
    state = opt.init(p)

    @jax.jit
    def step(p, state):
        g = jax.grad(residual)(p)
        updates, state = opt.update(g, state, p)
        return optax.apply_updates(p, updates), state

    p, state = step(p, state)  # compiled before the clock starts
    jax.block_until_ready(p)
    t0, steps, reached = time.perf_counter(), 0, float("inf")
    while time.perf_counter() - t0 < max_seconds:
        for _ in range(200):
            p, state = step(p, state)
        steps += 200
        err = np.abs(np.asarray(p[1])[det] * scale - truth) / truth
        reached = float(np.quantile(np.max(err, axis=1), 0.99))
        if reached <= 1e-4:
            break
    adam_seconds = time.perf_counter() - t0
    return dict(section="adam", size=size, texels=albedo.size, determined=int(det.sum()), fit_seconds=fit_seconds,
                adam_seconds=adam_seconds, adam_steps=steps, adam_p99=reached, ratio=adam_seconds / fit_seconds)


def coverage(n: int) -> dict:
    import diffphong as dp

    loaded = dp.load_scene(dp.DEFAULT_SCENE)
    camera = dp.Camera.look_at(eye=(0.3, 0.8, 3.2), target=(0, 0, 0), fov_y=40, width=48, height=48)
    scene = dp.Scene(loaded.scene.mesh, camera, loaded.scene.lights, loaded.scene.ambient)
    v, f = np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces)
    albedo = dp.Albedo.texture(np.random.default_rng(0).uniform(0.1, 0.9, (8, 16, 3)), dp.spherical_uv(v, f))
    clean = np.asarray(dp.render(scene, dp.Material(RA, albedo, RS, H)))
    inside = total = failed = 0
    globals_ = {"ra_r": [], "rs_r": [], "h": []}
    t0 = time.perf_counter()
    for seed in range(n):
        target = clean + np.random.default_rng(seed).normal(0, 0.01 * clean.max(), clean.shape)
        r = _fit(target, scene, albedo)
        if not r.success:
            failed += 1
            continue
        d = r.albedo_determined
        e = np.abs(np.asarray(r.albedo.values) - np.asarray(albedo.values))[d]
        inside, total = inside + int(np.sum(e <= 1.96 * r.albedo_stderr[d])), total + e.size
        for name, truth in (("ra_r", RA), ("rs_r", RS), ("h", H)):
            globals_[name].append(abs(r.params[name] - truth) <= 1.96 * r.stderr[name])
    return dict(section="coverage", fits=n, failed=failed, values=total, texels=inside / max(total, 1),
                **{k: float(np.mean(x)) for k, x in globals_.items()}, seconds=time.perf_counter() - t0)


def opengl_sphere(size: int = 96):
    """`(scene, material)`: the render benchmark's icosphere (subdivision 3) and lights with no ambient light
    (GL_MODULATE would multiply it by the texture), a seeded 32x16 texture over `spherical_uv`, rs 0.5, h 20."""
    import trimesh

    import diffphong as dp

    from .render import scene_at

    tm = trimesh.creation.icosphere(subdivisions=3)
    s = scene_at(dp.Mesh(tm.vertices, tm.faces), size, np.float64)
    m = s.mesh
    albedo = dp.Albedo.texture(np.random.default_rng(3).uniform(0.1, 0.9, (16, 32, 3)), dp.spherical_uv(m.vertices, m.faces))
    return dp.Scene(m, s.camera, s.lights, 0.0), dp.Material(0.0, albedo, 0.5, 20.0)


def opengl_scores(result, albedo, scene) -> dict:
    """How an albedo fit of an OpenGL target did: over the determined texels that no pixel within 2 px of the
    silhouette reads (*interior*), the median and largest relative error, the share within 1e-3 and within 3
    standard errors, and the same for those whose standard error is at most 1e-3."""
    from scipy.ndimage import binary_erosion

    covered, _, _, k, w = reads(albedo, scene)
    inner = binary_erosion(covered, iterations=2)[covered]
    rim = np.zeros(albedo.size, bool)
    rim[k[:, ~inner][w[:, ~inner] > 0]] = True
    truth = np.asarray(albedo.values)
    absolute = np.abs(np.asarray(result.albedo.values) - truth)
    relative, se = (absolute / truth).max(1), np.asarray(result.albedo_stderr)
    sel = np.asarray(result.albedo_determined) & ~rim
    sharp = sel & (se.max(1) <= 1e-3)
    return dict(interior=int(sel.sum()), median=float(np.median(relative[sel])), max=float(relative[sel].max()),
                within=float(np.mean(relative[sel] <= 1e-3)), within_3se=float(np.mean(absolute[sel] <= 3 * se[sel])),
                sharp=int(sharp.sum()), sharp_max=float(relative[sharp].max()) if sharp.any() else float("nan"))


def opengl() -> list[dict]:
    """OpenGL fixed-function texturing (`benchmarks.gl`: Gouraud, Blinn, GL_MODULATE, separate specular colour,
    float32) as the target: Spot at 512² with a 256² texture, and `opengl_sphere`; fitted back."""
    import fitting

    import diffphong as dp

    from .gl import GLRenderer, GLUnavailable

    try:
        gl = GLRenderer()
    except GLUnavailable as e:
        print(f"OpenGL: skipped ({e})")
        return []
    mesh, uv = _mesh_and_uv("spot.obj")
    spot = _views(mesh, 512, 1)[0]
    cases = [("spot", dp.Scene(spot.mesh, spot.camera, spot.lights, 0.0), dp.Material(0.0, dp.Albedo.texture(_texture(256), uv), RS, H)),
             ("sphere", *opengl_sphere())]
    rows = []
    for name, scene, material in cases:
        target = gl.render(scene, material, "gouraud").astype(np.float64)
        ours = np.asarray(dp.render(scene, material, shading="gouraud", specular="blinn"))
        covered = np.asarray(dp.rasterize(scene).mask)
        diff = np.abs(target - ours).max(-1)[covered]
        albedo = material.rd
        t0 = time.perf_counter()
        r = fitting.fit(target, scene, shading="gouraud", specular="blinn",
                        albedo=albedo.with_values(np.full((albedo.size, 3), 0.5)))
        rs, h = float(np.asarray(material.rs).max()), float(material.h)
        rows.append(dict(section="opengl", mesh=name, size=scene.camera.width, texels=albedo.size,
                         pixel_median=float(np.median(diff)), pixel_p99=float(np.quantile(diff, 0.99)),
                         success=r.success, rs=abs(r.params["rs_r"] - rs) / rs, h=abs(r.params["h"] - h) / h,
                         determined=int(r.albedo_determined.sum()), seconds=time.perf_counter() - t0,
                         **opengl_scores(r, albedo, scene)))
        print(rows[-1], flush=True)
    return rows


_MEMORY_CHILD = """
import resource, sys, time
import numpy as np, jax
jax.config.update("jax_enable_x64", True)
import diffphong as dp, fitting
from benchmarks.albedo import _mesh_and_uv, _texture, _views, RA, RS, H
size, texels = int(sys.argv[1]), int(sys.argv[2])
mesh, uv = _mesh_and_uv("spot.obj")
albedo = dp.Albedo.texture(_texture(texels), uv)
scene = _views(mesh, size, 1)[0]
target = np.asarray(dp.render(scene, dp.Material(RA, albedo, RS, H)))
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
r = fitting.fit(target, scene, shading="phong", specular="phong", albedo=albedo.with_values(np.full((albedo.size, 3), 0.5)))
print(before / 1024, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, time.perf_counter() - t0, int(r.success))
"""


def memory(size: int = 1024, texture: int = 512) -> dict:
    """The peak resident memory of a fresh process that renders Spot at `size`² with a `texture`² map and fits it
    (the first fit: compilation included), and the peak before the fit."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(size), str(texture)], cwd=REPO, capture_output=True,
                         text=True, check=True).stdout.split()
    before, peak, seconds, success = (float(x) for x in out[-4:])
    row = dict(section="memory", size=size, texels=texture * texture, before_mb=before, peak_mb=peak, seconds=seconds,
               success=bool(success))
    print(row, flush=True)
    return row


def ladder(n: int, size: int = 256, texture: int = 64) -> list[dict]:
    """`fit(albedo=[parts, texture])` with the default `model="auto"` at 1% noise on Spot (its own UVs, one view):
    `n` seeded targets each of a uniform material, two parts (faces split at the mesh's centre in x) and a
    texture; which rung the ladder stops at."""
    import fitting

    import diffphong as dp

    mesh, uv = _mesh_and_uv("spot.obj")
    scene = _views(mesh, size, 1)[0]
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    labels = (v[f].mean(1)[:, 0] > (v.min(0)[0] + v.max(0)[0]) / 2).astype(int)
    parts = dp.Albedo.parts(labels, [[0.8, 0.3, 0.2], [0.2, 0.4, 0.7]])
    tex = dp.Albedo.texture(_texture(texture), uv)
    rungs = [parts.with_values(np.full((2, 3), 0.5)), tex.with_values(np.full((tex.size, 3), 0.5))]
    rows = []
    for name, rd in (("uniform", np.array([0.6, 0.45, 0.3])), ("parts", parts), ("texture", tex)):
        clean = np.asarray(dp.render(scene, dp.Material(RA, rd, RS, H)))
        picks, seconds = [], []
        for seed in range(n):
            target = clean + np.random.default_rng(seed).normal(0, 0.01 * clean.max(), clean.shape)
            t0 = time.perf_counter()
            r = fitting.fit(target, scene, shading="phong", specular="phong", albedo=rungs)
            seconds.append(time.perf_counter() - t0)
            picks.append(("uniform" if r.albedo is None else r.albedo.kind) if r.success else "no success")
        rows.append(dict(section="ladder", target=name, fits=n, size=size, texels=tex.size,
                         **{f"picked_{k}": picks.count(k) for k in ("uniform", "parts", "texture", "no success")},
                         median_seconds=float(np.median(seconds[1:] or seconds))))
        print(rows[-1], flush=True)
    return rows


def _write(out: pathlib.Path, rec, spd, ad, cov, lad, ogl, mem) -> None:
    rows = rec + spd + [ad] + ([cov] if cov else []) + lad + ogl + [mem]
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(out / "albedo.csv", "w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(rows)
    lines = [f"# Albedo maps (`python -m benchmarks albedo`, {datetime.date.today()})", "",
             f"Machine: {platform.machine()}, {platform.system()}; float64; warm medians. Phong shading, two lights,"
             f" ra = {RA}, rs = {RS}, h = {H}; a checkerboard-plus-gradient texture.", "",
             "## Self-consistency (noise-free)", "",
             "| mesh | views | target | texels | touched | determined | median error | 99th pct | within 1e-6 |"
             " ra | rs | h | seconds |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rec:
        lines.append(f"| {r['mesh']} | {r['views']} | {r['size']}² | {r['texels']} | {r['touched']} | {r['determined']} |"
                     f" {r['median']:.1e} | {r['p99']:.1e} | {r['within']:.3f} | {r['ra']:.1e} | {r['rs']:.1e} |"
                     f" {r['h']:.1e} | {r['seconds']:.2f} |")
    lines += ["", "Errors are relative, over the determined texels. A texel counts as determined when its posterior"
              " variance is at most half its prior's; those read only in a combination with a texel the data do not"
              " fix are determined to that combination and carry its standard error (the tail of the errors).", "",
              "## Speed (Spot, one view)", "", "| target | texels | counted pixels | determined | seconds |",
              "|---|---|---|---|---|"]
    lines += [f"| {r['size']}² | {r['texels']} | {r['rows']} | {r['determined']} | {r['seconds']:.2f} |" for r in spd]
    lines += ["", f"Memory: a fresh process rendering Spot at {mem['size']}² and fitting a {int(np.sqrt(mem['texels']))}² texture"
              f" peaks at {mem['peak_mb']:.0f} MB resident ({mem['before_mb']:.0f} MB before the fit; the fit, compilation"
              f" included, {mem['seconds']:.1f} s; goal 2 GB)."]
    lines += ["", f"## Adam (optax, learning rate 1e-3) on the same rows ({ad['size']}², {ad['texels']} texels)", "",
              f"The fit: {ad['fit_seconds']:.2f} s. Adam: {ad['adam_seconds']:.1f} s, {ad['adam_steps']} steps, 99th"
              f" percentile of the determined texels' error {ad['adam_p99']:.1e} (goal 1e-4):"
              f" {ad['ratio']:.0f}x the fit's time" + (" (stopped before the goal)" if ad["adam_p99"] > 1e-4 else "") + "."]
    if cov:
        lines += ["", f"## Coverage at 1% noise ({cov['fits']} fits, the sphere at 48², an 8x16 texture)", "",
                  f"{cov['failed']} fits did not succeed. The determined texels' 95% intervals hold the truth in"
                  f" {cov['texels']:.3f} of {cov['values']} values; ra {cov['ra_r']:.3f}, rs {cov['rs_r']:.3f},"
                  f" h {cov['h']:.3f}. {cov['seconds']:.0f} s."]
    if lad:
        lines += ["", f"## The ladder at 1% noise (`albedo=[parts, texture]`, Spot at {lad[0]['size']}², a"
                  f" {int(np.sqrt(lad[0]['texels']))}² texture, model=\"auto\")", "",
                  "| target | fits | uniform | parts | texture | no success | median seconds |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['target']} | {r['fits']} | {r['picked_uniform']} | {r['picked_parts']} | {r['picked_texture']} |"
                  f" {r['picked_no success']} | {r['median_seconds']:.2f} |" for r in lad]
    if ogl:
        lines += ["", "## OpenGL-textured targets (`benchmarks.gl`: fixed-function Gouraud, Blinn, `GL_MODULATE` with a"
                  " separate specular colour, `GL_LINEAR`, float32; no ambient light)", "",
                  "Interior texels: determined, and read by no pixel within 2 px of the silhouette; *sharp*: of those, the"
                  " ones with a standard error of at most 1e-3.", "",
                  "| mesh | view | texels | pixels vs ours (median, p99) | success | rs | h | interior | median error |"
                  " within 1e-3 | within 3 SE | sharp | sharp's largest error | seconds |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['mesh']} | {r['size']}² | {r['texels']} | {r['pixel_median']:.1e}, {r['pixel_p99']:.1e} |"
                  f" {'yes' if r['success'] else 'no'} | {r['rs']:.1e} | {r['h']:.1e} | {r['interior']} | {r['median']:.1e} |"
                  f" {r['within']:.3f} | {r['within_3se']:.3f} | {r['sharp']} | {r['sharp_max']:.1e} | {r['seconds']:.1f} |"
                  for r in ogl]
    (out / "albedo.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    parser = argparse.ArgumentParser(prog="python -m benchmarks albedo", description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--texture", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--coverage", type=int, default=200, metavar="N")
    parser.add_argument("--adam-seconds", type=float, default=120.0)
    parser.add_argument("--ladder", type=int, default=20, metavar="N", help="seeded targets of each kind for the ladder")
    add_output_options(parser)
    args = parser.parse_args(argv)
    if not MESHES.is_dir():
        raise SystemExit(f"benchmarks: error: the shared meshes ({MESHES}) are not here")
    out = output_folder(args, OUTPUTS)
    out.mkdir(parents=True, exist_ok=True)
    rec = recovery(args.size, args.texture, args.repeats)
    spd = speed(args.repeats)
    ad = adam(256, 64, args.adam_seconds)
    print(ad, flush=True)
    cov = coverage(args.coverage) if args.coverage > 0 else None
    lad = ladder(args.ladder) if args.ladder > 0 else []
    ogl = opengl()
    mem = memory()
    _write(out, rec, spd, ad, cov, lad, ogl, mem)
    print((out / "albedo.md").read_text())
    return 0
