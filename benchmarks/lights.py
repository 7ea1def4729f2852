"""Lights fitted with the material (issue 26): accuracy and cost of `fitting.fit(..., free=...)`.

    python -m benchmarks lights [--size 256] [--repeats 5] [--coverage 1000] [--coverage-size 32]
                                [--out DIR | --docs] [--force]

The bundled sphere (Phong shading, Phong highlights, two RGB point lights, ambient 0.15) rendered in
float64 with both lights moved by 10-15 degrees and the second light's intensity scaled by 1.2 from
what the fit is told; fitted with model "rgb" and `free=("lights.position", "lights[1].intensity")`
(light 0's intensity the scale reference): 10 material and 9 light parameters.

- Recovery: the largest relative error over all 19 parameters, noise-free.
- Cost, warm (medians of `--repeats` calls after a warm-up, interleaved): the joint fit (its first
  step, the fit with the scene's lights, included) against the material-only fit of the same target
  with the true lights given, and against `scipy.optimize.least_squares` (trf, 2-point differences)
  on the same joint residual (our compiled model image, the rasterization and the rows' frames done for it)
  from the same start.
- An OpenGL fixed-function target (`benchmarks.gl`: Gouraud, Blinn highlights, float32) of the same
  moved and brightened scene, model rgb, `shading="gouraud"`, `specular="blinn"`: fitted with the same
  free parameters and position priors `N(scene file's value, SIGMA)` per axis (largest relative error
  over the 19 parameters, and the verdict); then with every intensity free and no reference (the fit
  must say which products are identified). Default options: at 256² OpenGL's rasterization rule
  leaves 2 of our covered rim pixels as background, which `edges="auto"` leaves out
  (`fitting._problem.rim_as_background`; fitted, they put ra 1e-3 off). Skipped, and said so, where
  no OpenGL context can be made.
- Coverage (`--coverage N` fits, default 1000): the sphere at `--coverage-size` (default 32²), 1%
  Gaussian noise, the true lights MOVED; each fit's position priors centred on a draw from
  N(truth, COVERAGE_SIGMA) per axis with that sigma; free as above. For each light parameter, the
  fraction of fits whose 95% interval (+- 1.96 standard errors) holds the truth, beside the 99%
  binomial interval of 0.95 for N fits.
Writes `lights.md`, `lights.csv` and `lights_coverage.csv` to the output folder.
"""

import argparse
import csv
import datetime
import pathlib
import platform

import numpy as np

from ._common import add_output_options, median_seconds, output_folder, REPO

OUTPUTS = ("lights.md", "lights.csv", "lights_coverage.csv")
FREE = ("lights.position", "lights[1].intensity")
LIGHTS = np.array([[2.0, 2.5, 3.0], [-2.5, 1.0, 2.0]])
MOVED = np.array([[2.6, 2.0, 2.9], [-2.2, 1.8, 2.2]])  # 13.6 and 13.7 degrees from LIGHTS, seen from the origin
SIGMA = 0.8  # the OpenGL case's position priors: about the perturbation's size (0.79 and 0.88)
INTENSITY = np.array([[1.0, 0.95, 0.9], [0.4, 0.45, 0.5]])


def _scene(size, position, intensity):
    import diffphong as dp

    mesh = dp.load_mesh(REPO / "data" / "meshes" / "sphere.obj")
    camera = dp.Camera.look_at(eye=(0.0, 0.4, 3.0), target=(0.0, 0.0, 0.0), fov_y=40.0, width=size, height=size)
    return dp.Scene(mesh, camera, dp.PointLights(position, intensity), 0.15)


def measure(size: int, repeats: int) -> list[dict]:
    import jax
    import jax.numpy as jnp

    import diffphong as dp
    import fitting
    from fitting import _lights
    from fitting._model import get_model

    jax.config.update("jax_enable_x64", True)
    material = dp.Material(ra=0.2, rd=(0.6, 0.45, 0.3), rs=0.4, h=25.0)
    truth = _scene(size, MOVED, INTENSITY * [[1.0], [1.2]])
    told = _scene(size, LIGHTS, INTENSITY)
    target = np.asarray(dp.render(truth, material, shading="phong"))
    kw = dict(shading="phong", specular="phong", model="rgb")
    joint = fitting.fit(target, told, free=FREE, **kw)
    names = joint.names
    want = _wanted(names)
    error = max(abs(joint.params[n] / want[n] - 1) for n in names)

    # scipy on the same joint residual: our compiled image at (material, lighting), the rasterization done
    from scipy.optimize import least_squares

    problem = fitting._problem.build_problem(target, told, shading="phong", specular="phong",
                                             interpolation="perspective", two_sided=False, mask=None, weights=None)
    _, rows = _lights._rows_of(problem)
    model, options = get_model("rgb"), dp.RenderOptions("phong", "phong")
    layout = _lights.Layout.of(_lights.blocks_of(FREE, told), told)
    base, tie = jnp.asarray(layout.base), jnp.asarray(layout.tie)
    sqrt_w, goal = jnp.sqrt(problem.weight), problem.target
    live = layout.live

    data = (*rows, (None,))
    frames = _lights._frames(options, data)  # the rows' frames, computed once as the joint solve does

    @jax.jit
    def residual(theta, z, frames):
        image = _lights._image_rows(model, options, data, frames, theta, base + tie @ z)
        return (sqrt_w * (image - goal)).reshape(-1)

    def scipy_residual(x):
        z = np.zeros(base.shape[0])
        z[live] = x[10:]
        return np.asarray(residual(jnp.asarray(x[:10]), jnp.asarray(z), frames))

    start = fitting.fit(target, told, **kw)  # ours starts from this fit's material too
    x0 = np.r_[model.theta_from_material(start.material) / np.r_[np.full(9, problem.scale), 1.0],
               layout.start(_lights._full(told))[live]]
    lower = np.r_[np.zeros(9), 1.0, np.full(live.size, -np.inf)]

    def scipy_fit():
        return least_squares(scipy_residual, x0, jac="2-point", method="trf", bounds=(lower, np.inf),
                             ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=2000)

    sol = scipy_fit()
    got = np.r_[sol.x[:9] * problem.scale, sol.x[9:]]
    scipy_error = max(abs(g / want[n] - 1) for n, g in zip(names, got))
    ours, material_only, scipy_s = median_seconds(lambda: fitting.fit(target, told, free=FREE, **kw), repeats,
                                                  lambda: fitting.fit(target, truth, **kw), scipy_fit)
    return [dict(size=size, parameters=len(names), method="diffphong joint", seconds=ours, error=error,
                 steps=joint.num_steps, success=joint.success, warm=True),
            dict(size=size, parameters=10, method="diffphong material only (true lights given)", seconds=material_only,
                 error=float("nan"), steps=-1, success=True, warm=True),
            dict(size=size, parameters=len(names), method="scipy trf, 2-point", seconds=scipy_s, error=scipy_error,
                 steps=int(sol.nfev + sol.njev * x0.size), success=bool(sol.status > 0), warm=True)]


def measure_ambient(size: int) -> list[dict]:
    """The joint fit with the ambient free too and no prior on it: only `ra * Ia` is identified. Its
    error: the largest over the parameters but ra and the ambient, and `ra * Ia`'s."""
    import jax

    import diffphong as dp
    import fitting

    jax.config.update("jax_enable_x64", True)
    material = dp.Material(ra=0.2, rd=(0.6, 0.45, 0.3), rs=0.4, h=25.0)
    target = np.asarray(dp.render(_scene(size, MOVED, INTENSITY * [[1.0], [1.2]]), material, shading="phong"))
    told = _scene(size, LIGHTS, INTENSITY)
    r = fitting.fit(target, told, free=FREE + ("ambient",), shading="phong", specular="phong", model="rgb")
    want = _wanted(r.names)
    ambient = np.asarray(r.scene.ambient)  # held at the scene's value where no prior pins it
    error = max([abs(r.params[n] / want[n] - 1) for n in r.names if n in want and not n.startswith("ra")]
                + [abs(r.params[f"ra_{c}"] * ambient[j] / (0.2 * 0.15) - 1) for j, c in enumerate("rgb")])
    return [dict(size=size, parameters=len(r.names), method="ambient free too, no prior (error: ra * Ia and the rest)",
                 seconds=r.wall_seconds, error=error, steps=r.num_steps, success=r.success, warm=False)]


def _shadow_scene(size, position):
    import trimesh

    import diffphong as dp
    from ._mitsuba import on_plane

    tm = on_plane(trimesh.creation.icosphere(subdivisions=3, radius=0.5))
    mesh = dp.Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))
    camera = dp.Camera.look_at(eye=(0.3, 1.5, 2.5), target=(0, -0.2, 0), fov_y=45.0, width=size, height=size)
    return dp.Scene(mesh, camera, dp.PointLights(position, [[1.0, 0.95, 0.9], [0.5, 0.5, 0.5]]), 0.1)


SHADOW_LIGHTS = np.array([[1.5, 2.5, 1.0], [-2.0, 2.0, 1.5]])
SHADOW_MOVED = SHADOW_LIGHTS + [[0.3, -0.2, 0.25], [0.2, 0.3, -0.2]]


def measure_shadows(size: int, repeats: int) -> list[dict]:
    """A sphere on a plane with cast shadows, both lights moved (free positions): the joint fit with
    `shadows=True` against the same fit of the unshadowed target without shadows, warm medians."""
    import jax

    import diffphong as dp
    import fitting

    from ._common import median_seconds

    jax.config.update("jax_enable_x64", True)
    material = dp.Material(ra=0.2, rd=(0.6, 0.45, 0.3), rs=0.4, h=25.0)
    truth, told = _shadow_scene(size, SHADOW_MOVED), _shadow_scene(size, SHADOW_LIGHTS)
    kw = dict(shading="phong", specular="phong", model="rgb", free="lights.position")
    rows = []
    for shadows in (True, False):
        target = np.asarray(dp.render(truth, material, shading="phong", shadows=shadows))
        r = fitting.fit(target, told, shadows=shadows, **kw)
        got = np.array([[r.params[f"lights[{i}].position_{c}"] for c in "xyz"] for i in range(2)])
        seconds = median_seconds(lambda: fitting.fit(target, told, shadows=shadows, **kw), repeats)
        rounds = f", {r.options['shadow_rounds']} solves" if shadows else ""
        rows.append(dict(size=size, parameters=len(r.names), method=f"sphere on a plane, shadows={shadows}{rounds}",
                         seconds=seconds, error=float(np.max(np.abs(got / SHADOW_MOVED - 1))), steps=r.num_steps,
                         success=r.success, warm=True))
    return rows


def _lights_wanted() -> dict:
    """The true values of the benchmark's 9 light parameters."""
    want = {f"lights[{i}].position_{c}": MOVED[i, j] for i in range(2) for j, c in enumerate("xyz")}
    return want | {f"lights[1].intensity_{c}": 1.2 * INTENSITY[1, j] for j, c in enumerate("rgb")}


def _wanted(names) -> dict:
    """The true values of the benchmark's 19 parameters (`names`: the fit's, material first)."""
    return dict(zip(names[:10], [0.2] * 3 + [0.6, 0.45, 0.3] + [0.4] * 3 + [25.0])) | _lights_wanted()


def measure_opengl(size: int) -> tuple[list[dict], str]:
    """The OpenGL target's rows (see the module docstring); `([], why)` where OpenGL is unavailable."""
    import diffphong as dp
    import fitting
    from .gl import GLRenderer, GLUnavailable

    try:
        gl = GLRenderer()
    except GLUnavailable as e:
        return [], f"OpenGL unavailable: {e}"
    material = dp.Material(ra=0.2, rd=(0.6, 0.45, 0.3), rs=0.4, h=25.0)
    target = gl.render(_scene(size, MOVED, INTENSITY * [[1.0], [1.2]]), material, "gouraud")
    told = _scene(size, LIGHTS, INTENSITY)
    kw = dict(shading="gouraud", specular="blinn", model="rgb")
    priors = {"lights.position": SIGMA}
    fit = fitting.fit(target, told, free=FREE, priors=priors, **kw)
    want = _wanted(fit.names)
    error = max(abs(fit.params[n] / want[n] - 1) for n in fit.names)
    rows = [dict(size=size, parameters=len(fit.names), method=f"OpenGL target, position priors sigma {SIGMA}",
                 seconds=fit.wall_seconds, error=error, steps=fit.num_steps, success=fit.success, warm=False)]
    free = fitting.fit(target, told, free=("lights.position", "lights.intensity"), priors=priors, **kw)
    said = "; ".join(free.options.get("identified", ())) or "(none named)"
    rows.append(dict(size=size, parameters=len(free.names), method="OpenGL target, every intensity free, no reference",
                     seconds=free.wall_seconds, error=float("nan"), steps=free.num_steps, success=free.success, warm=False))
    return rows, f"With every intensity free and no reference the fit reports success={free.success} and names as identified: {said}."


COVERAGE_SIGMA = 0.3


def coverage(n: int, size: int, seed: int = 0) -> tuple[list[dict], dict]:
    """The coverage study's rows (one per light parameter) and its run facts (module docstring)."""
    import time

    import jax
    from scipy.stats import binom

    import diffphong as dp
    import fitting

    jax.config.update("jax_enable_x64", True)
    material = dp.Material(ra=0.2, rd=(0.6, 0.45, 0.3), rs=0.4, h=25.0)
    truth = _scene(size, MOVED, INTENSITY * [[1.0], [1.2]])
    clean = np.asarray(dp.render(truth, material, shading="phong"))
    covered = np.asarray(dp.rasterize(truth).mask)
    peak = float(clean[covered].max())
    want = _lights_wanted()
    rng = np.random.default_rng(seed)
    hits, failed, t0 = {k: 0 for k in want}, 0, time.perf_counter()
    for _ in range(n):
        target = clean + rng.normal(0, 0.01 * peak, clean.shape)
        means = MOVED + rng.normal(0, COVERAGE_SIGMA, MOVED.shape)
        told = _scene(size, means, INTENSITY)
        fit = fitting.fit(target, told, free=FREE, priors={"lights.position": COVERAGE_SIGMA}, shading="phong",
                          specular="phong", model="rgb")
        if not fit.success:
            failed += 1
            continue
        for k, v in want.items():
            hits[k] += abs(fit.params[k] - v) <= 1.96 * fit.stderr[k]
    kept = n - failed
    low, high = (binom.ppf(q, kept, 0.95) / kept for q in (0.005, 0.995))
    rows = [dict(parameter=k, coverage=hits[k] / kept, low=low, high=high, inside=bool(low <= hits[k] / kept <= high))
            for k in want]
    return rows, dict(fits=n, failed=failed, size=size, seconds=time.perf_counter() - t0)


def _csv(path: pathlib.Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _write(rows: list[dict], out: pathlib.Path, repeats: int, note: str, cover: list[dict], facts: dict) -> None:
    _csv(out / "lights.csv", rows)
    joint = rows[0]
    lines = [f"# Lights fitted with the material (`python -m benchmarks lights`, {datetime.date.today()})", "",
             f"Machine: {platform.processor() or platform.machine()}, {platform.system()}; float64; medians of {repeats}"
             " interleaved calls after a warm-up. The bundled sphere at"
             f" {joint['size']}², Phong shading, model rgb, free {', '.join(FREE)} (light 0's intensity the reference),"
             " both lights moved 10-15 degrees and light 1 20% brighter than the fit is told; noise-free.", "",
             "| method | parameters | seconds | x the joint fit | largest relative error | steps (scipy: residual evaluations) | success |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        err = "-" if r["error"] != r["error"] else f"{r['error']:.1e}"
        steps = "-" if r["steps"] < 0 else str(r["steps"])
        ratio = f"{r['seconds'] / joint['seconds']:.2f}x" if r["warm"] else "-"
        lines.append(f"| {r['method']} | {r['parameters']} | {r['seconds']:.3f} | {ratio} |"
                     f" {err} | {steps} | {r['success']} |")
    lines += ["", "The first three rows are timed warm (medians); the OpenGL rows are single first calls (compilation"
              " included). " + note]
    if cover:
        _csv(out / "lights_coverage.csv", cover)
        lines += ["", f"## Coverage of the 95% intervals ({facts['fits']} fits, {facts['size']}², 1% noise,"
                  f" position priors sigma {COVERAGE_SIGMA} centred on draws from N(truth, {COVERAGE_SIGMA}))", "",
                  f"{facts['failed']} of {facts['fits']} fits did not succeed and are left out;"
                  f" {facts['seconds']:.0f} s in all. The 99% binomial interval of 0.95 over the"
                  f" {facts['fits'] - facts['failed']} others: [{cover[0]['low']:.3f}, {cover[0]['high']:.3f}].", "",
                  "| parameter | coverage | inside |", "|---|---|---|"]
        lines += [f"| {r['parameter']} | {r['coverage']:.3f} | {r['inside']} |" for r in cover]
    (out / "lights.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks lights", description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--coverage", type=int, default=1000, metavar="N", help="fits of the coverage study (0: none)")
    parser.add_argument("--coverage-size", type=int, default=32, metavar="PIXELS")
    add_output_options(parser)
    args = parser.parse_args(argv)
    out = output_folder(args, OUTPUTS)
    out.mkdir(parents=True, exist_ok=True)
    gl_rows, note = measure_opengl(args.size)
    rows = measure(args.size, args.repeats) + measure_ambient(args.size) + measure_shadows(args.size, args.repeats) + gl_rows
    cover, facts = coverage(args.coverage, args.coverage_size) if args.coverage > 0 else ([], {})
    _write(rows, out, args.repeats, note, cover, facts)
    print((out / "lights.md").read_text())
    return 0
