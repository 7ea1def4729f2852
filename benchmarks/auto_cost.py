"""What `model="auto"` (the default of `fitting.fit`) costs beside one `model="rgb"` fit.

`python -m benchmarks.auto_cost [--size 256] [--repeats 5]`: the default scene
(`diffphong.DEFAULT_SCENE`: sphere, two lights, its rgb-white-specular material) rendered at
`size`², fitted noise-free and with 1% Gaussian noise (of the peak); each fit warm (the first
call of each kind compiles and is not timed; then `repeats` calls, median), all in one process,
float64. Prints the times, the ratio auto / rgb (the goal: at most 2) and the model chosen,
and, for comparison, auto with every rung from its own start grid (`cold`: as before the
ladder started each rung from the one below).
"""

import argparse
import statistics
import time

import jax
import numpy as np


def _timed(fn, repeats: int):
    fn()  # compiles: not timed
    times, result = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.auto_cost", description=__doc__)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    import diffphong as dp
    import fitting
    from fitting import _select

    loaded = dp.load_scene(dp.DEFAULT_SCENE)
    cam = loaded.scene.camera
    camera = dp.Camera(cam.eye, cam.target, cam.up, cam.fov_y, args.size, args.size)
    scene = loaded.scene if args.size == cam.width == cam.height else dp.Scene(
        loaded.scene.mesh, camera, loaded.scene.lights, loaded.scene.ambient)
    clean = np.asarray(dp.render(scene, loaded.material, **loaded.options.as_dict()))
    noisy = clean + 0.01 * clean.max() * np.random.default_rng(0).standard_normal(clean.shape)
    print(f"default scene at {args.size}x{args.size}, truth {loaded.material}, {jax.devices()[0].platform},"
          f" median of {args.repeats} warm calls")
    print(f"{'target':>10} {'rgb s':>8} {'auto s':>8} {'auto/rgb':>9} {'cold s':>8} {'cold/rgb':>9}  chosen (rmse)")
    for label, target in (("noise-free", clean), ("1% noise", noisy)):
        t_rgb, rgb = _timed(lambda: fitting.fit(target, scene, loaded.options, model="rgb"), args.repeats)
        t_auto, auto = _timed(lambda: fitting.fit(target, scene, loaded.options, model="auto"), args.repeats)
        warm, _select.WARM = _select.WARM, ()
        try:
            t_cold, cold = _timed(lambda: fitting.fit(target, scene, loaded.options, model="auto"), args.repeats)
        finally:
            _select.WARM = warm
        same = cold.model == auto.model and all(abs(cold.params[k] - v) <= 1e-6 * max(abs(v), 1e-3)
                                                for k, v in auto.params.items())
        print(f"{label:>10} {t_rgb:8.3f} {t_auto:8.3f} {t_auto / t_rgb:9.2f} {t_cold:8.3f} {t_cold / t_rgb:9.2f}"
              f"  {auto.model} ({auto.rmse:.3g}; rgb alone {rgb.rmse:.3g}; same answer as cold: {same})")
        for c in auto.candidates:
            print(f"{'':>12}{c['label']:>20} k={c['k']:2d} BIC {c['bic']:12.1f}{' <- chosen' if c['chosen'] else ''}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
