"""`diffphong demo`: render the bundled default scene with its known material and fit it back."""

import argparse
import pathlib
import time


def arguments(parser: argparse.ArgumentParser) -> None:
    import diffphong as dp

    from ._fit import SOLVERS
    from ._model import MODELS

    parser.add_argument("--scene", type=pathlib.Path, default=dp.DEFAULT_SCENE, help="default: the bundled scene")
    parser.add_argument("--model", choices=MODELS, default="rgb")
    parser.add_argument("--solver", choices=SOLVERS, default="lm")
    parser.add_argument("--noise", type=float, default=0.01, help="noise sigma relative to the peak (0.01)")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import diffphong as dp

    from ._fit import fit
    from ._model import get_model

    loaded = dp.load_scene(args.scene)
    if loaded.material is None:
        raise dp.DiffPhongError(f"{args.scene}: the demo needs a [material] to render and recover")
    start = time.perf_counter()
    target = np.asarray(dp.render(loaded.scene, loaded.material, loaded.options))
    print(f"rendered {args.scene.name} ({target.shape[1]}x{target.shape[0]}) in {time.perf_counter() - start:.2f} s")
    truth = get_model(args.model).theta_from_material(loaded.material)
    rng = np.random.default_rng(args.seed)
    runs = [("noise-free", target)]
    if args.noise > 0:
        runs.append((f"{args.noise:g} noise", target + args.noise * target.max() * rng.standard_normal(target.shape)))
    ok = True
    for label, t in runs:
        r = fit(t, loaded.scene, model=args.model, solver=args.solver, **loaded.options.as_dict())
        ok &= r.success
        print(f"\nfit of the {label} target: {'success' if r.success else 'FAILED ' + r.message}, {r.num_steps} steps,"
              f" {r.timing()}")
        print(f"  {'param':>6} {'true':>10} {'recovered':>12} {'stderr':>10} {'rel. error':>10}")
        for name, value in zip(r.names, truth):
            got, se = r.params[name], r.stderr[name]
            print(f"  {name:>6} {value:10.6g} {got:12.8g} {se:10.2g} {abs(got - value) / value:10.1e}")
    return 0 if ok else 1
