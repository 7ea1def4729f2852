"""The `diffphong fit` and `diffphong demo` commands (registered into `diffphong._cli`)."""

import argparse
import pathlib
import time

import numpy as np

DEFAULT_SCENE = pathlib.Path(__file__).resolve().parents[1] / "data" / "scenes" / "default.toml"


def _enable_x64(args) -> None:
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def _fit_arguments(parser: argparse.ArgumentParser) -> None:
    from diffphong._cli import _material_arg
    from diffphong._shading import INTERPOLATIONS, SHADINGS, SPECULARS

    from ._fit import LOSSES, SOLVERS
    from ._model import MODELS

    parser.add_argument("targets", nargs="+", type=pathlib.Path, metavar="TARGET", help="target image(s)")
    parser.add_argument("--scene", action="append", type=pathlib.Path, required=True,
                        help="TOML scene of the target (one, or one per target, in order)")
    parser.add_argument("--shading", choices=SHADINGS + ("auto",), help="default: the scene file's, else phong")
    parser.add_argument("--specular", choices=SPECULARS + ("auto",), help="default: the scene file's, else phong")
    parser.add_argument("--interpolation", choices=INTERPOLATIONS)
    parser.add_argument("--two-sided", action="store_true", default=None)
    parser.add_argument("--model", choices=MODELS + ("auto",), default="gray",
                        help="material model; auto: the ladder diffuse, gray, rgb-white-specular, rgb by BIC")
    parser.add_argument("--solver", choices=SOLVERS, default="lm")
    parser.add_argument("--loss", choices=LOSSES, default="l2")
    parser.add_argument("--mask", type=pathlib.Path, action="append", help="mask image(s): pixels > 0 count")
    parser.add_argument("--init", type=_material_arg, metavar="RA,RD,RS,H", help="start (default: data-driven)")
    parser.add_argument("--max-steps", type=int, default=256)
    parser.add_argument("--starts", type=int, default=1, help="multi-start: number of starts (default 1)")
    parser.add_argument("--json", type=pathlib.Path, help="write the result as JSON")
    parser.add_argument("--render", type=pathlib.Path, metavar="FITTED", help="write the fitted image(s)")
    parser.add_argument("--force", action="store_true", help="overwrite existing output files")
    parser.add_argument("--float32", action="store_true", help="fit in float32 (default float64)")
    parser.add_argument("--verbose", action="store_true", help="print one line per iteration")


def _outputs(path: pathlib.Path | None, n: int) -> list[pathlib.Path]:
    if path is None:
        return []
    return [path] if n == 1 else [path.with_name(f"{path.stem}-{i}{path.suffix}") for i in range(n)]


def _fit(args: argparse.Namespace) -> int:
    _enable_x64(args)
    import diffphong as dp
    from diffphong._atomic import check_writable_output, write_text_atomic
    from diffphong._cli import render_options
    from diffphong._errors import DiffPhongError

    from ._fit import fit

    loaded = [dp.load_scene(s) for s in args.scene]
    inputs = [*args.targets, *args.scene, *(args.mask or []), *(s.mesh_path for s in loaded)]
    outs = _outputs(args.render, len(args.targets))
    written = [*outs, *([args.json] if args.json else [])]
    if len({p.resolve() for p in written}) < len(written):
        raise DiffPhongError("--json and --render name the same file: give each output its own path")
    for out in written:
        check_writable_output(out, force=args.force, inputs=inputs)
    if outs:
        from diffphong._image_io import _check_extension

        for out in outs:
            _check_extension(out)
    options = render_options(loaded[0].options, args)
    init = None
    if args.init is not None:
        try:
            init = dp.Material(*args.init)
        except DiffPhongError as e:
            raise type(e)(f"--init: {e}") from e
    result = fit(
        [str(t) for t in args.targets], [s.scene for s in loaded], model=args.model, solver=args.solver,
        loss=args.loss, init=init, mask=[str(m) for m in args.mask] if args.mask else None,
        max_steps=args.max_steps, starts=args.starts, verbose=args.verbose, **options,
    )
    print(result.summary())
    if args.json:
        write_text_atomic(args.json, result.to_json() + "\n")
        print(f"wrote {args.json}")
    for out, image in zip(outs, result.images()):
        dp.write_image(out, image)
        print(f"wrote {out}")
    return 0 if result.success else 1


def _demo_arguments(parser: argparse.ArgumentParser) -> None:
    from ._fit import SOLVERS
    from ._model import MODELS

    parser.add_argument("--scene", type=pathlib.Path, default=DEFAULT_SCENE, help="default: the bundled scene")
    parser.add_argument("--model", choices=MODELS, default="rgb")
    parser.add_argument("--solver", choices=SOLVERS, default="lm")
    parser.add_argument("--noise", type=float, default=0.01, help="noise sigma relative to the peak (0.01)")
    parser.add_argument("--seed", type=int, default=0)


def _demo(args: argparse.Namespace) -> int:
    _enable_x64(args)
    import diffphong as dp
    from diffphong._errors import DiffPhongError

    from ._fit import fit
    from ._model import get_model

    loaded = dp.load_scene(args.scene)
    if loaded.material is None:
        raise DiffPhongError(f"{args.scene}: the demo needs a [material] to render and recover")
    start = time.perf_counter()
    target = np.asarray(dp.render(loaded.scene, loaded.material, **loaded.options))
    print(f"rendered {args.scene.name} ({target.shape[1]}x{target.shape[0]}) in {time.perf_counter() - start:.2f} s")
    truth = get_model(args.model).theta_from_material(loaded.material)
    rng = np.random.default_rng(args.seed)
    runs = [("noise-free", target)]
    if args.noise > 0:
        runs.append((f"{args.noise:g} noise", target + args.noise * target.max() * rng.standard_normal(target.shape)))
    ok = True
    for label, t in runs:
        r = fit(t, loaded.scene, model=args.model, solver=args.solver, **loaded.options)
        ok &= r.success
        print(f"\nfit of the {label} target: {'success' if r.success else 'FAILED ' + r.message}, {r.num_steps} steps,"
              f" {r.compile_seconds:.2f} s compile + {r.run_seconds * 1e3:.1f} ms solve")
        print(f"  {'param':>6} {'true':>10} {'recovered':>12} {'stderr':>10} {'rel. error':>10}")
        for name, value in zip(r.names, truth):
            got, se = r.params[name], r.stderr[name]
            print(f"  {name:>6} {value:10.6g} {got:12.8g} {se:10.2g} {abs(got - value) / value:10.1e}")
    return 0 if ok else 1


def register() -> None:
    from diffphong._cli import SUBCOMMANDS, add_subcommand

    if not any(c.name == "fit" for c in SUBCOMMANDS):
        add_subcommand("fit", "recover a Phong material from target image(s) of known scene(s)", _fit_arguments, _fit)
        add_subcommand("demo", "render the bundled scene with a known material and fit it back", _demo_arguments, _demo)
        from . import _stability

        add_subcommand("stability", "run the failure study and write stability.md with charts",
                       _stability._arguments, _stability._run)
