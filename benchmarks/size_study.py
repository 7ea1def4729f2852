"""`python -m benchmarks sizes`: one study over image sizes 32² to 1024²: programs compiled, padded work.

Fits the bundled default scene (its mesh, lights, Phong shading and specular) at `--fits`
image sizes (width and height log-uniform in 32..1024 from `--seed`, and the four corners
32x32, 1024x1024, 32x1024 and 1024x32) with one model, in one process, and records per fit:
the executables JAX made (`jax.monitoring`), the wall time spent compiling
(`FitResult.compile_wall_seconds`), the fit's wall time, its rows and their size class, and the
padded share of the work of a pass over the rows and over the pixels (`fitting._tiles`: the part
of the last tile past the data). Targets are drawn with the fit's own size-classed programs
(`benchmarks.soak.target_of`), with 1% noise.

Writes `sizes.csv` and `sizes.md` to `--out` (default `bench-results/`; `--docs`: `docs/`).
"""

import argparse
import pathlib
import time

import jax
import numpy as np

from ._common import machine, output_folder, write_csv
from .soak import target_of

OUTPUTS = ("sizes.csv", "sizes.md")


def _padded(n: int) -> float:
    from fitting import _tiles

    capacity = _tiles.row_class(n)
    work = _tiles.tiles_for(n, capacity) * _tiles.tile_rows(capacity)
    return (work - n) / work


def run(args) -> list[dict]:
    jax.config.update("jax_enable_x64", True)
    import diffphong as dp
    import fitting
    from fitting import _tiles

    made = [0]

    def count(event, duration, **kwargs):
        made[0] += event == "/jax/core/compile/backend_compile_duration"

    jax.monitoring.register_event_duration_secs_listener(count)
    base = dp.load_scene(dp.DEFAULT_SCENE)
    options = base.options
    rng = np.random.default_rng(args.seed)
    sizes = [(32, 32), (1024, 1024), (32, 1024), (1024, 32)]
    sizes += [tuple(int(round(x)) for x in np.exp(rng.uniform(np.log(32), np.log(1024), 2))) for _ in range(args.fits)]
    rows = []
    for i, (w, h) in enumerate(sizes, 1):
        c = base.scene.camera
        scene = dp.Scene(base.scene.mesh, dp.Camera(c.eye, c.target, c.up, c.fov_y, w, h), base.scene.lights,
                         base.scene.ambient)
        clean = target_of(scene, base.material, options.shading, options.specular)
        noise = np.random.default_rng(i).normal(0, 0.01 * float(np.max(clean)), clean.shape) * (clean > 0)
        before = made[0]
        r = fitting.fit(clean + noise, scene, shading=options.shading, specular=options.specular, model=args.model)
        n = r.num_residuals // 3
        rows.append(dict(width=w, height=h, rows=n, row_class=_tiles.row_class(n), padded_rows=round(_padded(n), 4),
                         pixel_class=_tiles.row_class(w * h), padded_pixels=round(_padded(w * h), 4),
                         made=made[0] - before, programs=made[0], compile_s=round(r.compile_wall_seconds, 3),
                         wall_s=round(r.wall_seconds, 3), success=bool(r.success)))
        s = rows[-1]
        print(f"{i:3d} {w:5d}x{h:<5d} rows {n:7d} (class {s['row_class']:7d}, {100 * s['padded_rows']:4.1f}% padded)"
              f"  made {s['made']:3d}  compile {s['compile_s']:6.2f} s  wall {s['wall_s']:6.2f} s", flush=True)
    return rows


def report(rows: list[dict], args, out: pathlib.Path) -> None:
    info = machine()
    sized = [r for r in rows if r["rows"] >= 256]
    warm = [r["wall_s"] for r in rows if r["made"] == 0]
    cold = [r for r in rows if r["made"] > 0]
    lines = ["# One study over image sizes 32² to 1024²", "",
             f"`python -m benchmarks sizes --fits {args.fits} --seed {args.seed} --model {args.model}`, run"
             f" {time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cores']} cores), jax {info['jax']}: the bundled"
             f" default scene at {len(rows)} image sizes (the four corners and {args.fits} drawn), in one process.", "",
             "| goal | met | measured |", "|---|---|---|",
             f"| <= 40 programs for the study | {'yes' if rows[-1]['programs'] <= 40 else 'no'} |"
             f" {rows[-1]['programs']} executables made in all |",
             f"| <= 25% padded work at any size | {'yes' if max(r['padded_rows'] for r in sized) <= 0.25 else 'no'} |"
             f" rows: at most {100 * max(r['padded_rows'] for r in sized):.1f}% (problems of 256 rows and more),"
             f" pixels: at most {100 * max(r['padded_pixels'] for r in rows if r['width'] * r['height'] >= 256):.1f}% |",
             f"| a new size of a known class compiles nothing | {'yes' if len(cold) < len(rows) else 'no'} |"
             f" {len(rows) - len(cold)} of {len(rows)} fits made no program |", "",
             f"Fits that compiled: {len(cold)}, {sum(r['compile_s'] for r in cold):.1f} s compiling in all"
             f" (median {np.median([r['compile_s'] for r in cold]):.2f} s a fit, {np.median([r['made'] for r in cold]):.0f}"
             f" executables); the others: median wall time {1e3 * np.median(warm):.0f} ms"
             f" (max {1e3 * max(warm):.0f} ms)." if warm and cold else "", "",
             "| size | rows | row class | padded rows | pixel class | padded pixels | executables made | compile s | wall s |",
             "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['width']}x{r['height']} | {r['rows']} | {r['row_class']} | {100 * r['padded_rows']:.1f}% |"
              f" {r['pixel_class']} | {100 * r['padded_pixels']:.1f}% | {r['made']} | {r['compile_s']:.2f} | {r['wall_s']:.2f} |"
              for r in rows]
    (out / "sizes.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks sizes", description=__doc__.splitlines()[0])
    p.add_argument("--fits", type=int, default=60, help="drawn sizes beside the four corners (default 60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default="rgb-white-specular", help="the model of every fit (default rgb-white-specular)")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("bench-results"))
    p.add_argument("--docs", action="store_true", help="write into the repository's docs/")
    p.add_argument("--force", action="store_true", help="replace results already in the output folder")
    args = p.parse_args(argv)
    if args.fits < 0:
        raise SystemExit("benchmarks sizes: error: --fits must be at least 0")
    out = output_folder(args, OUTPUTS)
    rows = run(args)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "sizes.csv")
    report(rows, args, out)
    print(f"wrote {out / 'sizes.md'}")
    return 0
