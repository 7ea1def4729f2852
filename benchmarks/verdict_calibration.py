"""Calibrates the goodness-of-fit verdict (fitting._verdict) from fresh draws.

Every fit draws its own scene (mesh from the bundled set and ../shared/meshes where present,
size from `SIZES`, camera azimuth and elevation, one or two lights at the eye plus N(0, 1.2)
offsets, material) and its own noise, seeded by `(--seed, row, fit)`, so a row of N fits is N
trials, not one image repeated. Each mesh carries one (shading, specular, model) of `CONFIGS`,
so the compiled programs are those of a few dozen (mesh, size, options); fits run grouped by
size, then mesh.

Rows on correctly modelled targets (flagged = a false alarm):
- `white-*`: Gaussian noise of sigma 0.1-5% of the target's peak, independent per value;
  `blur-1%`: the same noise (sigma 1% before) blurred by the 3x3 binomial kernel; `bin-1%`:
  noise of sigma 1% constant over 2x2 blocks.
- `jpeg90`, `jpeg75`: a 1%-noise render through `write_image(.jpg, quality=)`; `png8`,
  `png16`, `exr-half`: noise-free renders through `write_image`; the fit reads the file.
- `gl-*`: the OpenGL peer (`benchmarks.gl`): fixed-function Gouraud + Blinn, and GLSL Phong
  shading with the Phong specular `(R.E)^h`, each given as float32 and as float64 arrays.
- `mitsuba`: Mitsuba 3 (`scalar_rgb`, `direct`, `diffuse` BSDF of albedo rho, one `directional`
  emitter of irradiance E, box filter) of convex meshes (no cast shadows: the model has none),
  fitted with rd = rho / pi, a point light 1e5 away in the emitter's direction with intensity E,
  no ambient, default options: its silhouette pixels are antialiased, and the fitter leaves them
  out itself (`edges="auto"`: the target bleeds into the background next to its silhouette).

Misfit kinds (flagged = detected), each noise-free and at 1% on the same scenes: the key light
moved 20 degrees about the object; another mesh of the set; an RGB target fitted gray; a
coarse (icosphere 1-2) Gouraud target fitted with Phong shading; Phong highlights fitted with
Blinn's and Blinn's with Phong's. For each noisy misfit fit, the non-centrality
`lambda = RSS / sigma^2` of the noise-free target's best fit, sigma the known noise; a
noise-free target's lambda is infinite and its `systematic` (that fit's) is what to read.

    python benchmarks/verdict_calibration.py --fits 400 --out docs/verdict-calibration.md
    python benchmarks/verdict_calibration.py --fits 20 --rows white-1% gl-ff-f64 moved   # a smoke run
"""

import argparse
import datetime
import os
import pathlib
import shlex
import subprocess
import sys
import tempfile
import time
from types import SimpleNamespace
import zlib
from dataclasses import dataclass, field

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]  # this checkout's packages

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from scipy import stats  # noqa: E402

import diffphong as dp  # noqa: E402
import fitting  # noqa: E402
from fitting._verdict import DEFAULT_TOLERANCE  # noqa: E402

SIZES = (40, 64, 128, 256)
MESHES = ("sphere.obj", "torus.obj", "cylinder.obj", "cone.obj",  # bundled
          "spot.obj", "suzanne.obj", "teapot.obj", "stanford-bunny.obj")  # ../shared/meshes, where present
CREASED = {"cylinder.obj": 30.0, "cone.obj": 30.0}
CONFIGS = (("phong", "phong", "gray"), ("phong", "blinn", "rgb"), ("gouraud", "blinn", "gray"),
           ("gouraud", "phong", "rgb"))  # mesh i gets CONFIGS[i % 4]
MITSUBA_MESHES = ("sphere.obj", "ico3", "ico4", "cylinder.obj")  # convex: no cast shadows
MITSUBA_SPP = 32
LAMBDA_BINS = (10.0, 30.0)
NOISY_LEVEL = 0.01

CORRECT_ROWS = ("white-0.1%", "white-1%", "white-3%", "white-5%", "blur-1%", "bin-1%", "jpeg90", "jpeg75",
                "png8", "png16", "exr-half", "gl-ff-f32", "gl-ff-f64", "glsl-f32", "glsl-f64", "mitsuba")
MISFITS = {
    "moved": "light moved 20 deg",
    "mesh": "another mesh",
    "gray": "RGB target fitted gray",
    "gouraud": "coarse Gouraud target fitted with Phong shading",
    "phong-blinn": "Phong highlight fitted with Blinn",
    "blinn-phong": "Blinn highlight fitted with Phong",
}
ROWS = CORRECT_ROWS + tuple(MISFITS)


@dataclass
class Spec:
    """One fit's scene: what `draw` chose."""

    mesh: str
    size: int
    eye: np.ndarray
    lights: np.ndarray
    intensity: np.ndarray
    ambient: float
    material: dict
    config: tuple
    other: str = ""  # misfit "mesh": the target's mesh
    axis: np.ndarray = field(default_factory=lambda: np.zeros(3))  # misfit "moved": rotation axis

    def key(self) -> tuple:
        return (self.mesh, self.size, tuple(np.round(self.eye, 9)), tuple(np.round(self.lights.ravel(), 9)))


class Library:
    """Meshes by name (loaded once), the OpenGL peer and Mitsuba (made on first use)."""

    def __init__(self, shared: pathlib.Path):
        self.paths = {}
        for name in MESHES:
            for folder in (ROOT / "data" / "meshes", shared):
                if (folder / name).exists():
                    self.paths[name] = folder / name
                    break
        self.meshes, self.gl, self.mi, self.folder = {}, None, None, pathlib.Path(tempfile.mkdtemp(prefix="calib-"))

    @property
    def names(self) -> list[str]:
        return [n for n in MESHES if n in self.paths]

    def config(self, name: str) -> tuple:
        return CONFIGS[MESHES.index(name) % len(CONFIGS)] if name in MESHES else CONFIGS[0]

    def mesh(self, name: str) -> dp.Mesh:
        if name not in self.meshes:
            if name.startswith("ico"):
                ico = trimesh.creation.icosphere(subdivisions=int(name[3:]))
                self.meshes[name] = dp.Mesh(ico.vertices, ico.faces)
            else:
                self.meshes[name] = dp.load_mesh(self.paths[name], crease_angle=CREASED.get(name)).normalized()
        return self.meshes[name]

    def opengl(self):
        if self.gl is None:
            from benchmarks.gl import GLRenderer

            self.gl = GLRenderer()
        return self.gl

    def mitsuba(self):
        if self.mi is None:
            import mitsuba as mi

            mi.set_variant("scalar_rgb")
            self.mi = mi
        return self.mi

    def obj(self, name: str) -> pathlib.Path:
        """The mesh as an OBJ file with our vertex normals (Mitsuba reads it)."""
        path = self.folder / f"{name.replace('.', '_')}.obj"
        if not path.exists():
            m = self.mesh(name)
            v, n, f = np.asarray(m.vertices), np.asarray(m.vertex_normals), np.asarray(m.faces) + 1
            with open(path, "w") as fh:
                fh.writelines(f"v {a:.17g} {b:.17g} {c:.17g}\n" for a, b, c in v)
                fh.writelines(f"vn {a:.17g} {b:.17g} {c:.17g}\n" for a, b, c in n)
                fh.writelines(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in f)
        return path


def _material(rng, model: str) -> dict:
    k = 3 if model == "rgb" else 1
    out = dict(ra=rng.uniform(0.1, 0.4, k), rd=rng.uniform(0.3, 0.8, k), rs=rng.uniform(0.2, 0.6, k),
               h=float(np.exp(rng.uniform(np.log(5.0), np.log(100.0)))))
    return {key: (v if key == "h" else (tuple(v) if k == 3 else float(v[0]))) for key, v in out.items()}


def _eye(rng) -> np.ndarray:
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(-0.2, 0.8)
    return 3.0 * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])


def draw(rng, lib: Library, row: str) -> Spec:
    """A fresh scene for one fit of `row`."""
    names = list(MITSUBA_MESHES) if row == "mitsuba" else lib.names
    if row == "gouraud":
        names = ["ico1", "ico2"]
    mesh = names[rng.integers(len(names))]
    size = int(SIZES[rng.integers(len(SIZES))])
    eye = _eye(rng)
    if row == "mitsuba":
        while True:  # a light on the camera's side, so the object is seen lit
            d = eye + rng.normal(0, 1.2, 3)
            if d @ eye / (np.linalg.norm(d) * 3.0) > 0.3:
                break
        return Spec(mesh, size, eye, 1e5 * d[None] / np.linalg.norm(d), np.full((1, 3), rng.uniform(0.8, 1.6)), 0.0,
                    dict(ra=0.0, rd=float(rng.uniform(0.3, 0.9)) / np.pi, rs=0.0, h=1.0), ("phong", "phong", "diffuse"))
    n = 1 + int(rng.integers(2))
    lights = eye + rng.normal(0, 1.2, (n, 3))
    intensity = np.repeat(np.array([rng.uniform(0.4, 0.7), rng.uniform(0.1, 0.3)])[:n, None], 3, axis=1)
    config = lib.config(mesh)
    if row == "gl-ff-f32" or row == "gl-ff-f64":
        config = ("gouraud", "blinn", config[2])
    elif row.startswith("glsl"):
        config = ("phong", "phong", config[2])
    elif row == "gouraud":
        config = ("gouraud", "phong", "gray")
    elif row == "phong-blinn":
        config = (config[0], "phong", config[2])
    elif row == "blinn-phong":
        config = (config[0], "blinn", config[2])
    material = _material(rng, "rgb" if row == "gray" else config[2])
    if row == "gray":  # a clearly coloured diffuse part
        material["rd"] = tuple(rng.permutation([rng.uniform(0.6, 0.8), rng.uniform(0.35, 0.5), rng.uniform(0.1, 0.25)]))
    spec = Spec(mesh, size, eye, lights, intensity, float(rng.uniform(0.1, 0.25)), material, config)
    if row == "mesh":
        others = [m for m in lib.names if m != mesh]
        spec.other = others[rng.integers(len(others))]
    if row == "moved":
        a = rng.normal(size=3)
        spec.axis = np.cross(lights[0], a) / np.linalg.norm(np.cross(lights[0], a))
    return spec


def scene_of(lib: Library, spec: Spec, mesh: str | None = None, lights=None) -> dp.Scene:
    cam = dp.Camera.look_at(spec.eye, (0.0, 0.0, 0.0), fov_y=50.0, width=spec.size, height=spec.size)
    lights = spec.lights if lights is None else lights
    return dp.Scene(lib.mesh(mesh or spec.mesh), cam, dp.PointLights(lights, spec.intensity), spec.ambient)


def _rotate(p: np.ndarray, axis: np.ndarray, degrees: float) -> np.ndarray:
    t = np.deg2rad(degrees)
    return p * np.cos(t) + np.cross(axis, p) * np.sin(t) + axis * (axis @ p) * (1 - np.cos(t))


def _blur(noise: np.ndarray) -> np.ndarray:
    k = np.array([1.0, 2.0, 1.0]) / 4
    p = np.pad(noise, ((1, 1), (1, 1), (0, 0)), mode="reflect")
    rows = k[0] * p[:, :-2] + k[1] * p[:, 1:-1] + k[2] * p[:, 2:]
    return k[0] * rows[:-2] + k[1] * rows[1:-1] + k[2] * rows[2:]


def _binned(rng, shape) -> np.ndarray:
    h, w, c = shape
    small = rng.standard_normal(((h + 1) // 2, (w + 1) // 2, c))
    return np.repeat(np.repeat(small, 2, axis=0), 2, axis=1)[:h, :w]


def _mitsuba(lib: Library, spec: Spec, seed: int) -> np.ndarray:
    mi = lib.mitsuba()
    d = spec.lights[0] / np.linalg.norm(spec.lights[0])
    rho = spec.material["rd"] * np.pi
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "fov": 50.0, "fov_axis": "y",
                   "to_world": mi.ScalarTransform4f().look_at(origin=spec.eye.tolist(), target=[0, 0, 0], up=[0, 1, 0]),
                   "sampler": {"type": "independent", "sample_count": MITSUBA_SPP},
                   "film": {"type": "hdrfilm", "width": spec.size, "height": spec.size, "rfilter": {"type": "box"},
                            "pixel_format": "rgb"}},
        "shape": {"type": "obj", "filename": str(lib.obj(spec.mesh)), "face_normals": False,
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [rho] * 3}}},
        "light": {"type": "directional", "direction": (-d).tolist(),
                  "irradiance": {"type": "rgb", "value": spec.intensity[0].tolist()}},
    })
    return np.asarray(mi.render(scene, seed=seed), np.float64)


@dataclass
class Fit:
    row: str
    key: tuple
    flagged: bool
    success: bool
    structure: float
    systematic: float
    correlation: float
    lam: float = float("nan")
    clean_systematic: float = float("nan")
    differing: int = 0  # peers: covered pixels more than 1% of the peak from our render of the scene


def _fit(target, scene, config, **kw):
    """The fit, or for a target the fitter refuses (e.g. constant on every pixel that counts: a
    drawn scene that shows too little of its mesh) a stand-in counted under "other failures"."""
    shading, specular, model = config
    try:
        return fitting.fit(target, scene, shading=shading, specular=specular, model=model, **kw)
    except fitting.FitError as e:
        nan = float("nan")
        return SimpleNamespace(explained=None, success=False, structure=nan, systematic=nan, noise_correlation=nan,
                               rmse=nan, num_residuals=0, message=str(e))


def _record(row, spec, r, **kw) -> Fit:
    return Fit(row, spec.key(), r.explained is False, bool(r.success), float(r.structure), float(r.systematic),
               float(r.noise_correlation), **kw)


def run_correct(lib: Library, row: str, spec: Spec, rng, tmp: pathlib.Path) -> Fit:
    scene = scene_of(lib, spec)
    material = dp.Material(**spec.material)
    shading, specular, model = spec.config
    kw, ours = {}, None
    if row.startswith("gl-"):  # not "glsl"
        gl = lib.opengl()
        target = gl.render(scene, material, "gouraud")
        target = target if row.endswith("f32") else target.astype(np.float64)
        ours = dp.render(scene, material, shading="gouraud", specular="blinn")
    elif row.startswith("glsl"):
        target = lib.opengl().render(scene, material, "phong")
        target = target if row.endswith("f32") else target.astype(np.float64)
        ours = dp.render(scene, material, shading="phong", specular="phong")
    elif row == "mitsuba":
        target = _mitsuba(lib, spec, int(rng.integers(2**31)))
        if "rgb-diffuse" in fitting.MODELS:
            spec.config = ("phong", "phong", "rgb-diffuse")
        ours = dp.render(scene, material, shading="phong", specular="phong")
    else:
        clean = np.asarray(dp.render(scene, material, shading=shading, specular=specular), np.float64)
        sigma = clean.max()
        if row.startswith("white"):
            target = clean + float(row[6:-1]) / 100 * sigma * rng.standard_normal(clean.shape)
        elif row == "blur-1%":
            target = clean + NOISY_LEVEL * sigma * _blur(rng.standard_normal(clean.shape))
        elif row == "bin-1%":
            target = clean + NOISY_LEVEL * sigma * _binned(rng, clean.shape)
        elif row.startswith("jpeg"):
            noisy = clean + NOISY_LEVEL * sigma * rng.standard_normal(clean.shape)
            target = dp.write_image(tmp / "t.jpg", noisy, quality=int(row[4:]))
        elif row in ("png8", "png16"):
            target = dp.write_image(tmp / "t.png", clean, bits=int(row[3:]))
        elif row == "exr-half":
            target = dp.write_image(tmp / "t.exr", clean, bits=16)
        else:
            raise ValueError(row)
    differing = 0
    if ours is not None:
        ours = np.asarray(ours, np.float64)
        counted = np.asarray(dp.rasterize(scene).mask) & kw.get("mask", True)
        differing = int(np.sum(counted & (np.max(np.abs(target - ours), axis=-1) > 0.01 * ours.max())))
    return _record(row, spec, _fit(target, scene, spec.config, **kw), differing=differing)


def run_misfit(lib: Library, kind: str, spec: Spec, rng) -> tuple[Fit, Fit]:
    """The noise-free fit and the 1% fit of one misfit scene."""
    scene = scene_of(lib, spec)
    material = dp.Material(**spec.material)
    shading, specular, model = spec.config
    target_scene, fit_config = scene, spec.config
    if kind == "moved":
        lights = spec.lights.copy()
        lights[0] = _rotate(lights[0], spec.axis, 20.0)
        target_scene = scene_of(lib, spec, lights=lights)
    elif kind == "mesh":
        target_scene = scene_of(lib, spec, mesh=spec.other)
    elif kind == "gray":
        fit_config = (shading, specular, "gray")
    elif kind == "gouraud":
        fit_config = ("phong", specular, model)
    elif kind == "phong-blinn":
        fit_config = (shading, "blinn", model)
    elif kind == "blinn-phong":
        fit_config = (shading, "phong", model)
    clean = np.asarray(dp.render(target_scene, material, shading=shading, specular=specular), np.float64)
    r0 = _fit(clean, scene, fit_config)
    sigma = NOISY_LEVEL * clean.max()
    rss = r0.rmse**2 * r0.num_residuals
    r1 = _fit(clean + sigma * rng.standard_normal(clean.shape), scene, fit_config)
    return (_record(kind + ":0", spec, r0, lam=float("inf"), clean_systematic=float(r0.systematic)),
            _record(kind + ":1%", spec, r1, lam=float(rss / sigma**2), clean_systematic=float(r0.systematic)))


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    a = (1 - level) / 2
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a, k + 1, n - k))
    return lo, hi


def _rate(k: int, n: int) -> str:
    if n == 0:
        return "-"
    lo, hi = clopper_pearson(k, n)
    return f"{k}/{n} ({100 * lo:.1f}-{100 * hi:.1f}%)"


def summarise(fits: list[Fit], label: str, misfit: bool, tolerance: float) -> dict:
    n = len(fits)
    k = sum(f.flagged for f in fits)
    structure = np.array([f.structure for f in fits])
    systematic = np.array([f.systematic for f in fits])
    out = dict(row=label, fits=n, scenes=len({f.key for f in fits}), flagged=_rate(k, n),
               other=sum((not f.success) and not f.flagged for f in fits),
               structure_median=np.nanmedian(structure) if n else np.nan,
               structure_max=np.nanmax(structure) if n else np.nan,
               structure_min=np.nanmin(structure) if n else np.nan,
               systematic_median=np.nanmedian(systematic) if n else np.nan,
               differing=f"{int(np.median([f.differing for f in fits]))} / {max(f.differing for f in fits)}" if n else "-")
    if misfit:
        lam = np.array([f.lam for f in fits])
        big = np.array([f.clean_systematic > tolerance for f in fits], bool)
        flagged = np.array([f.flagged for f in fits], bool)
        finite = np.isfinite(lam)
        out["lambda_median"] = float(np.median(lam)) if n else np.nan
        bins = [(lam < LAMBDA_BINS[0]), (lam >= LAMBDA_BINS[0]) & (lam < LAMBDA_BINS[1]), (lam >= LAMBDA_BINS[1])]
        out["by_lambda"] = [_rate(int(np.sum(flagged & b)), int(np.sum(b))) if finite.all() else "-" for b in bins]
        goal = (lam >= LAMBDA_BINS[1]) & big
        out["goal"] = _rate(int(np.sum(flagged & goal)), int(np.sum(goal)))
        out["below_tolerance"] = int(np.sum(~big))
    return out


def _fmt(x) -> str:
    if isinstance(x, str):
        return x
    if isinstance(x, (int, np.integer)):
        return str(x)
    return "-" if not np.isfinite(x) else (f"{x:.3g}" if x < 1e4 else f"{x:.2e}")


def table(summaries: list[dict]) -> list[str]:
    correct = [s for s in summaries if "lambda_median" not in s]
    misfit = [s for s in summaries if "lambda_median" in s]
    lines = []
    if correct:
        lines += ["| correctly modelled target | fits | scenes | flagged (95% CI) | other failures | median structure"
                  " | max structure | median systematic | pixels off by > 1% (median / max) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {s['row']} | {s['fits']} | {s['scenes']} | {s['flagged']} | {s['other']} | "
                  f"{_fmt(s['structure_median'])} | {_fmt(s['structure_max'])} | {_fmt(s['systematic_median'])} | "
                  f"{s['differing'] if s['row'].startswith(('gl', 'mitsuba')) else ''} |" for s in correct]
    if misfit:
        lines += ["", "| misfit | fits | scenes | flagged (95% CI) | min / median structure | median systematic"
                  " | median lambda | flagged at lambda < 10 | 10-30 | >= 30 | >= 30 and systematic > tolerance |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {s['row']} | {s['fits']} | {s['scenes']} | {s['flagged']} | {_fmt(s['structure_min'])} / "
                  f"{_fmt(s['structure_median'])} | {_fmt(s['systematic_median'])} | {_fmt(s['lambda_median'])} | "
                  + " | ".join(s["by_lambda"]) + f" | {s['goal']} |" for s in misfit]
    return lines


def _jobs(rows, fits: int, seed: int, lib: Library) -> list:
    jobs = []
    for row in rows:
        tag = zlib.crc32(row.encode())
        for i in range(fits):
            rng = np.random.default_rng([seed, tag, i, 0])
            jobs.append((row, draw(rng, lib, row), np.random.default_rng([seed, tag, i, 1])))
    return sorted(jobs, key=lambda j: (j[1].size, j[1].mesh, ROWS.index(j[0])))  # reuse compiled programs


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fits", type=int, default=400, help="fits per row (fresh scene and noise each)")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS, metavar="ROW",
                        help=f"rows to run (default all): {' '.join(ROWS)}")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, help="write the tables as Markdown here")
    parser.add_argument("--shared", type=pathlib.Path, default=ROOT.parent / "shared" / "meshes",
                        help="the shared test meshes (default ../shared/meshes beside the checkout)")
    parser.add_argument("--cache", type=pathlib.Path, help="a persistent compilation cache folder")
    args = parser.parse_args()
    if args.cache:
        dp.enable_compilation_cache(args.cache)
    dp.set_program_budget(400)  # ~100 memory maps each: well below vm.max_map_count
    lib = Library(args.shared)
    t0 = time.perf_counter()
    results: dict[str, list[Fit]] = {}
    seconds: dict[str, float] = {}
    jobs = _jobs(args.rows, args.fits, args.seed, lib)
    with tempfile.TemporaryDirectory() as tmp:
        for n, (row, spec, rng) in enumerate(jobs):
            t = time.perf_counter()
            if row in MISFITS:
                for f in run_misfit(lib, row, spec, rng):
                    results.setdefault(f.row, []).append(f)
            else:
                results.setdefault(row, []).append(run_correct(lib, row, spec, rng, pathlib.Path(tmp)))
            seconds[row] = seconds.get(row, 0.0) + time.perf_counter() - t
            if (n + 1) % 200 == 0:
                print(f"  {n + 1}/{len(jobs)} fits, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    summaries = []
    for row in args.rows:
        if row in MISFITS:
            for suffix, level in ((":0", "noise-free"), (":1%", "1%")):
                summaries.append(summarise(results[row + suffix], f"{MISFITS[row]}, {level}", True, DEFAULT_TOLERANCE))
        else:
            summaries.append(summarise(results[row], row, False, DEFAULT_TOLERANCE))
    lines = table(summaries)
    print("\n".join(lines))
    print(f"\n{len(jobs)} scenes, {wall:.0f} s; per row: " + ", ".join(f"{r} {s:.0f} s" for r, s in seconds.items()))
    print(f"meshes: {', '.join(lib.names)}")
    if args.out:
        write_docs(args, lines, lib, wall)


def write_docs(args, lines, lib: Library, wall: float):
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True).stdout.strip()
    except OSError:
        commit = "?"
    command = "python benchmarks/verdict_calibration.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    head = [
        "# Verdict calibration",
        "",
        f"Generated {datetime.date.today().isoformat()} at commit {commit} by",
        "",
        f"    {command}",
        "",
        f"({wall / 60:.0f} min on {os.cpu_count()} shared cores). Every fit draws its own scene and noise (the"
        " script's docstring says how); a row's *scenes* counts the distinct scenes among its fits. *Flagged* is"
        " `explained is False` (the verdict calls a misfit) with its 95% Clopper-Pearson interval; *other failures*"
        " are `success=False` fits the verdict did not flag. *systematic* is relative to the target's peak; the"
        f" tolerance is {DEFAULT_TOLERANCE:g}. Meshes: {', '.join(lib.names)}; sizes {', '.join(f'{s}²' for s in SIZES)}.",
        "",
        "Noise levels are sigma over the target's peak. `blur-1%` is white noise of 1% blurred by the 3x3 binomial"
        " kernel (0.375% per pixel after); `bin-1%` is 1% noise constant over 2x2 blocks. JPEG rows are 1%-noise"
        " renders written at that quality; PNG and EXR rows are noise-free renders through `write_image`."
        f" Mitsuba: {MITSUBA_SPP} samples a pixel, box filter, convex meshes ({', '.join(MITSUBA_MESHES)}), model"
        f" `{'rgb-diffuse' if 'rgb-diffuse' in fitting.MODELS else 'diffuse'}`, default options: the fitter leaves"
        " the antialiased silhouette's pixels out itself (`edges=\"auto\"`).",
        "",
        "Each misfit kind's noise-free and 1% rows share their scenes. lambda = RSS of the noise-free target's best"
        " fit / sigma², sigma the 1% noise: what any test could at best detect; below lambda = 30 no verdict can"
        " promise detection. For noise-free rows lambda is infinite: read the systematic residual, and the last"
        " column counts the fits whose misfit is above the tolerance.",
        "",
    ]
    args.out.write_text("\n".join(head + lines) + "\n")


if __name__ == "__main__":
    main()
