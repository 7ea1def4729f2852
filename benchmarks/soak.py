"""`python -m benchmarks soak`: many varied fits in one process, and what they cost over time.

Each fit draws (from `--seed`) an image size (the side of its square log-uniform in
32..`--max-size`, its aspect ratio log-uniform in 1:2..2:1, odd sizes included), a bundled
mesh (sphere or cylinder), two lights placed and coloured at random, Phong shading with
Phong specular or Gouraud with Blinn's (OpenGL's), a model (gray, rgb-white-specular,
diffuse, or auto one time in five), a solver (lm, or varpro one time in ten) and a material,
renders its target with 1% noise, and fits it. Every `--every` fits it samples: the fits per
second since the last sample, the wall time JAX spent compiling
(`diffphong.compile_wall_seconds`), the executables made and alive
(`diffphong.live_programs`), the process's memory mappings (`/proc/self/maps`) and its
resident memory (`/proc/self/status`).

Targets are drawn with the fit's own size-classed programs (its rasterization and terms at
every covered pixel, combined with the material as `diffphong.render` combines them): a
`diffphong.render` per image size would compile a program per size, the user's cost, not the
fitter's, which this benchmark measures.

Writes `soak.csv` (one row per sample), `soak.md` (the table, the goals) and `soak.png` (the
chart, where matplotlib is installed) to `--out` (default `bench-results/`; `--docs`: `docs/`).
"""

import argparse
import pathlib
import sys
import time

import jax
import numpy as np

from ._common import REPO, machine, output_folder, write_csv

OUTPUTS = ("soak.csv", "soak.md", "soak.png")
MESHES = ("sphere.obj", "cylinder.obj")
LIGHTS = 2  # placed and coloured at random; their number is fixed (each count is other programs' shapes)
MODES = (("phong", "phong"), ("gouraud", "blinn"))  # (shading, specular): the seed's and OpenGL's
MODELS = ("gray", "rgb-white-specular", "diffuse", "auto")
MODEL_ODDS = (0.35, 0.3, 0.15, 0.2)


def _maps() -> int:
    with open("/proc/self/maps") as f:
        return sum(1 for _ in f)


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class _Compiles:
    """The executables JAX made (compiled or loaded), from its monitoring events."""

    def __init__(self):
        self.count = 0
        jax.monitoring.register_event_duration_secs_listener(self._on)

    def _on(self, event, duration, **kwargs):
        self.count += event == "/jax/core/compile/backend_compile_duration"


def draw(rng: np.random.Generator, max_size: int) -> dict:
    """One fit's settings."""
    side, aspect = np.exp(rng.uniform(np.log(32), np.log(max_size))), np.exp(rng.uniform(np.log(0.5), np.log(2)))
    w, h = max(int(round(side * np.sqrt(aspect))), 16), max(int(round(side / np.sqrt(aspect))), 16)
    lights, mode = LIGHTS, int(rng.integers(len(MODES)))
    model = str(rng.choice(MODELS, p=MODEL_ODDS))
    return dict(
        width=w, height=h, mesh=str(rng.choice(MESHES)), lights=lights,
        positions=rng.normal(0, 1.2, (lights, 3)) + np.array([0.5, 1.5, 3.0]),
        intensity=rng.uniform(0.5, 1.0, (lights, 3)), shading=MODES[mode][0], specular=MODES[mode][1], model=model,
        solver="varpro" if model != "auto" and rng.uniform() < 0.1 else "lm",
        ra=rng.uniform(0.1, 0.3, 3), rd=rng.uniform(0.3, 0.8, 3), rs=rng.uniform(0.2, 0.8),
        h=float(np.exp(rng.uniform(np.log(5), np.log(100)))),
        azimuth=rng.uniform(-0.6, 0.6), noise_seed=int(rng.integers(2**31)),
    )


@jax.jit
def _image(ambient, diffuse, coef, base, coefficients, h):
    """`A ra + D rd + S(h) rs` `(3, P)`: one program per size class (eager operations would make one each)."""
    from diffphong.lighting import combine, specular_sum

    return combine(ambient, diffuse, specular_sum(coef, base, h), *coefficients)


def target_of(scene, material, shading: str, specular: str) -> np.ndarray:
    """The noise-free image of `scene` (`(H, W, 3)`), from the fit's size-classed terms at every covered pixel."""
    import diffphong as dp
    from fitting import _problem, _tiles

    raster = _problem._rasterized(scene)
    pixels = np.flatnonzero(raster.covered)
    rows = _tiles.row_class(pixels.size)
    view = _problem.View(scene=scene, target=None, pixels=pixels, weight=None, saturated=0, nonfinite=0)
    local, view_of = _problem._row_layout([view], rows)
    options = dp.RenderOptions(shading, specular)
    terms, _ = _problem._terms_reused([raster], local, view_of, _tiles.tiles_for(pixels.size, rows), options,
                                      scene.mesh.vertices.dtype)
    coefficients = np.stack([np.broadcast_to(np.asarray(x, float), (3,)) for x in (material.ra, material.rd, material.rs)])
    values = _image(terms.ambient, terms.diffuse, terms.coef, terms.base, coefficients, float(material.h))
    image = np.zeros((scene.camera.height * scene.camera.width, 3))
    image[pixels] = np.asarray(values).T[: pixels.size]
    return image.reshape(scene.camera.height, scene.camera.width, 3)


def _scene(d: dict, meshes: dict):
    import diffphong as dp

    eye = 3.0 * np.array([np.sin(d["azimuth"]), 0.3, np.cos(d["azimuth"])])
    camera = dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=45.0, width=d["width"], height=d["height"])
    return dp.Scene(meshes[d["mesh"]], camera, dp.PointLights(d["positions"], d["intensity"]), 0.15)


def _material(d: dict):
    import diffphong as dp

    if d["model"] == "gray":
        return dp.Material(d["ra"][0], d["rd"][0], d["rs"], d["h"])
    if d["model"] == "diffuse":  # gray and matte
        return dp.Material(d["ra"][0], d["rd"][0], 0.0, 1.0)
    return dp.Material(d["ra"], d["rd"], d["rs"], d["h"])


def run(args) -> list[dict]:
    jax.config.update("jax_enable_x64", True)
    import diffphong as dp
    import fitting

    meshes = {name: dp.load_mesh(pathlib.Path(dp.__file__).parent / "data" / name) for name in MESHES}
    compiles = _Compiles()
    dp.set_program_budget(dp.program_budget())  # starts diffphong's listener: compile_wall_seconds from here
    rng = np.random.default_rng(args.seed)
    samples: list[dict] = []
    start = last = time.perf_counter()
    failures = errors = 0
    for i in range(1, args.fits + 1):
        d = draw(rng, args.max_size)
        scene = _scene(d, meshes)
        clean = target_of(scene, _material(d), d["shading"], d["specular"])
        noise = np.random.default_rng(d["noise_seed"]).normal(0, 0.01 * float(np.max(clean)), clean.shape)
        try:
            result = fitting.fit(clean + noise * (clean > 0), scene, shading=d["shading"], specular=d["specular"],
                                 model=d["model"], solver=d["solver"])
            failures += not result.success
        except fitting.FitError as e:  # a draw whose object leaves the view, say: counted, not fatal
            errors += 1
            print(f"fit {i}: {e}", file=sys.stderr)
        if i % args.every == 0 or i == args.fits:
            now = time.perf_counter()
            window = args.every if i % args.every == 0 else i % args.every
            samples.append(dict(
                fits=i, elapsed_s=round(now - start, 2), fits_per_s=round(window / (now - last), 3),
                compile_s=round(dp.compile_wall_seconds(start, now), 2), compiles=compiles.count, live=dp.live_programs(),
                budget=dp.program_budget(), maps=_maps(), rss_mb=round(_rss_mb(), 1), failed=failures, errors=errors,
            ))
            last = now
            s = samples[-1]
            print(f"{i:5d} fits  {s['elapsed_s']:8.1f} s  {s['fits_per_s']:6.2f} fits/s  compile {s['compile_s']:7.1f} s"
                  f"  live {s['live']:4d}  maps {s['maps']:6d}  rss {s['rss_mb']:7.1f} MB", flush=True)
    return samples


def goals(samples: list[dict], warmup: int = 200) -> list[tuple[str, bool, str]]:
    """The issue's goals, each `(goal, met, measured)`."""
    after = [s for s in samples if s["fits"] >= warmup]
    out = []
    if after:
        base = after[0]
        for key, name in (("maps", "mappings"), ("rss_mb", "RSS")):
            growth = max(s[key] for s in after) / base[key] - 1
            out.append((f"{name} grow <= 10% after the first {warmup} fits", growth <= 0.10,
                        f"{100 * growth:+.1f}% ({base[key]} at {base['fits']} fits, max {max(s[key] for s in after)})"))
    worst = max(s["live"] - s["budget"] for s in samples)
    out.append(("live executables <= the budget at every sample", worst <= 0,
                f"max {max(s['live'] for s in samples)} (budget {samples[-1]['budget']})"))
    total = samples[-1]["elapsed_s"]
    out.append((f"{samples[-1]['fits']} fits in <= 20 minutes", total <= 1200, f"{total / 60:.1f} min"))
    return out


def report(samples: list[dict], args, out: pathlib.Path) -> None:
    info = machine()
    lines = ["# Soak: varied fits in one process", "",
             f"`python -m benchmarks soak --fits {args.fits} --every {args.every} --seed {args.seed}"
             f" --max-size {args.max_size}`, run {time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cores']} cores),"
             f" jax {info['jax']}.", "",
             "Each fit draws its image size (a side of 32 to the maximum, an aspect ratio of 1:2 to 2:1), mesh,"
             " two lights' positions and colours, shading and specular form, model, solver and material from the"
             " seed (`benchmarks/soak.py`).", "",
             "| goal | met | measured |", "|---|---|---|"]
    lines += [f"| {g} | {'yes' if ok else 'no'} | {m} |" for g, ok, m in goals(samples)]
    last = samples[-1]
    lines += ["", f"{last['fits']} fits in {last['elapsed_s']:.0f} s ({last['fits'] / last['elapsed_s']:.2f} fits/s"
              f" overall), {last['compile_s']:.0f} s of it compiling ({last['compiles']} executables made);"
              f" {last['failed']} fits reported failure, {last['errors']} raised.", "",
              "| fits | elapsed s | fits/s | compile s | executables made | live | mappings | RSS MB |",
              "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {s['fits']} | {s['elapsed_s']:.0f} | {s['fits_per_s']:.2f} | {s['compile_s']:.0f} | {s['compiles']}"
              f" | {s['live']} | {s['maps']} | {s['rss_mb']:.0f} |" for s in samples]
    (out / "soak.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fits = [s["fits"] for s in samples]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    axes[0].plot(fits, [s["fits_per_s"] for s in samples])
    axes[0].set(xlabel="fits", ylabel="fits / s (window)", title="speed")
    axes[1].plot(fits, [s["live"] for s in samples], label="live executables")
    axes[1].axhline(samples[-1]["budget"], color="grey", ls="--", label="budget")
    axes[1].set(xlabel="fits", title="programs")
    axes[1].legend()
    axes[2].plot(fits, [s["maps"] / 1000 for s in samples], label="mappings (thousands)")
    axes[2].plot(fits, [s["rss_mb"] / 1000 for s in samples], label="RSS (GB)")
    axes[2].set(xlabel="fits", title="memory")
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(out / "soak.png", dpi=100)
    plt.close(fig)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks soak", description=__doc__.splitlines()[0])
    p.add_argument("--fits", type=int, default=2000, help="fits to run (default 2000)")
    p.add_argument("--every", type=int, default=50, help="sample every this many fits (default 50)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-size", type=int, default=256, help="largest image side (default 256)")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("bench-results"))
    p.add_argument("--docs", action="store_true", help="write into the repository's docs/")
    p.add_argument("--force", action="store_true", help="replace results already in the output folder")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.fits < 1 or args.every < 1 or args.max_size < 32:
        raise SystemExit("benchmarks soak: error: --fits and --every must be positive, --max-size at least 32")
    out = output_folder(args, OUTPUTS)
    samples = run(args)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(samples, out / "soak.csv")
    report(samples, args, out)
    print(f"wrote {out / 'soak.md'}")
    return 0
