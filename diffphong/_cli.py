"""The `diffphong` command line: argparse subcommands, one project-wide error policy.

A subcommand is a `Subcommand(name, help, add_arguments, run)` in `SUBCOMMANDS` (or added with
`add_subcommand` before `main` runs): `add_arguments(parser)` declares its arguments, `run(args)`
does the work and returns the exit code. Any `DiffPhongError` or `OSError` from `run` becomes one
line `diffphong: error: ...` on stderr and exit code 2 (a traceback only with `--debug`).
"""

import argparse
import pathlib
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from ._atomic import check_writable_output
from ._camera import Camera
from ._errors import DiffPhongError
from ._image_io import MAX_PIXELS, _check_extension, write_image
from ._scene import Material, Scene
from ._scene_file import load_scene
from ._shading import INTERPOLATIONS, SHADINGS, SPECULARS, render

EXIT_ERROR = 2


class Subcommand(NamedTuple):
    """One `diffphong NAME ...` command.

    **Fields:**

    - `name`: the word on the command line.
    - `help`: one line for `diffphong --help`.
    - `add_arguments`: `add_arguments(parser)` declares the command's arguments.
    - `run`: `run(args) -> int` does the work and returns the exit code.
    """

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# ---- shared argument helpers, for render and for the commands that also take a scene ----

def _material_arg(text: str):
    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"expected four numbers ra,rd,rs,h, e.g. 0.2,0.6,0.5,30; got {text!r}")
    return values


def add_render_options(parser: argparse.ArgumentParser) -> None:
    """Declare `--shading`, `--specular`, `--interpolation`, `--two-sided`, `--width`, `--height`
    and `--material`, each overriding the scene file (defaults `None`: use the file's)."""
    g = parser.add_argument_group("rendering (overrides the scene file)")
    g.add_argument("--shading", choices=SHADINGS, help="shading model (file's [render], else phong)")
    g.add_argument("--specular", choices=SPECULARS, help="specular term: R.E (phong) or N.H (blinn)")
    g.add_argument("--interpolation", choices=INTERPOLATIONS, help="attribute interpolation")
    g.add_argument("--two-sided", action="store_true", default=None, help="light back faces too")
    g.add_argument("--width", type=int, metavar="W", help="image width in pixels")
    g.add_argument("--height", type=int, metavar="H", help="image height in pixels")
    g.add_argument("--material", type=_material_arg, metavar="RA,RD,RS,H",
                   help="gray material coefficients, e.g. 0.2,0.6,0.5,30 (else the file's [material])")


def _option_value(flag: str, make):
    try:
        return make()
    except DiffPhongError as e:
        raise type(e)(f"{flag}: {e}") from e


def scene_from_args(args: argparse.Namespace):
    """Load `args.scene` and apply the options of `add_render_options`.

    **Returns:** `(loaded, material, options)`: the `LoadedScene` with its camera resized as asked,
    the material (`--material`, else the file's) and the `render` keyword arguments (the file's
    `[render]` overridden by the command line).

    **Raises:** `DiffPhongError` for a bad file or if there is no material at all.
    """
    loaded = load_scene(args.scene)
    scene = loaded.scene
    if args.width is not None or args.height is not None:
        c = scene.camera
        width = c.width if args.width is None else args.width
        height = c.height if args.height is None else args.height
        if width > 0 and height > 0 and width * height > MAX_PIXELS:
            raise DiffPhongError(f"--width/--height: {width}x{height} is more than the limit of {MAX_PIXELS} pixels")
        camera = _option_value("--width/--height", lambda: Camera(
            c.eye, c.target, c.up, c.fov_y, width, height, c.projection, c.ortho_height, c.near))
        loaded = loaded._replace(scene=Scene(scene.mesh, camera, scene.lights, scene.ambient))
    if args.material is not None:
        material = _option_value("--material", lambda: Material(*(np.float64(v) for v in args.material)))
    elif loaded.material is not None:
        material = loaded.material
    else:
        raise DiffPhongError(f"{loaded.path}: no [material] in the scene file; pass --material RA,RD,RS,H")
    return loaded, material, render_options(loaded.options, args)


def render_options(file_options: dict, args: argparse.Namespace) -> dict:
    """The scene file's `[render]` options, overridden by those given on the command line."""
    options = dict(file_options)
    for key in ("shading", "specular", "interpolation", "two_sided"):
        if getattr(args, key) is not None:
            options[key] = getattr(args, key)
    return options


# ---- render ----

def _render_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", type=pathlib.Path, help="the TOML scene file")
    parser.add_argument("-o", "--output", type=pathlib.Path, required=True,
                        help="the image to write: .exr, .hdr, .tif, .png or .jpg (linear floats or sRGB)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output file")
    add_render_options(parser)


def _render(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    loaded, material, options = scene_from_args(args)
    out = check_writable_output(args.output, force=args.force, inputs=(loaded.path, loaded.mesh_path))
    _check_extension(out)
    image = np.asarray(render(loaded.scene, material, **options))
    write_image(out, image)
    h, w = image.shape[:2]
    shading = options.get("shading", "phong")
    print(f"wrote {out} ({w}x{h}, {shading} shading) in {time.perf_counter() - start:.2f} s")
    return 0


def _bench_arguments(parser: argparse.ArgumentParser) -> None:
    from ._bench import _arguments

    _arguments(parser)


def _bench(args: argparse.Namespace) -> int:
    from ._bench import _run

    return _run(args)


SUBCOMMANDS: list[Subcommand] = [
    Subcommand("render", "render a TOML scene to an image file", _render_arguments, _render),
    Subcommand("bench", "measure speed and accuracy against peers (OpenGL, scipy, Adam)", _bench_arguments, _bench),
]


def add_subcommand(name: str, help: str, add_arguments, run) -> None:
    """Register `diffphong NAME` (see `Subcommand`); call before `main`."""
    SUBCOMMANDS.append(Subcommand(name, help, add_arguments, run))


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one subparser per entry of `SUBCOMMANDS`."""
    from . import __version__  # here, not at the top: __init__ may import this module

    parser = argparse.ArgumentParser(prog="diffphong", description="Differentiable Phong rendering in JAX.")
    parser.add_argument("--version", action="version", version=f"diffphong {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in SUBCOMMANDS:
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        # SUPPRESS: an absent --debug after the command must not reset one given before it.
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
        command.add_arguments(p)
        p.set_defaults(_run=command.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run `diffphong` with `argv` (default `sys.argv[1:]`) and return the exit code.

    **Returns:** the subcommand's code (0 on success, also for `--help` and `--version`); 2 for
    a usage error (reported by argparse) or a `DiffPhongError`/`OSError` (one line on stderr).
    """
    try:
        from fitting._cli import register  # the fitter's commands; imported late to avoid a cycle

        register()
    except ImportError:
        pass
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help, --version and usage errors: argparse has printed them
        return e.code if isinstance(e.code, int) else EXIT_ERROR
    try:
        return args._run(args)
    except KeyboardInterrupt:
        print("diffphong: interrupted", file=sys.stderr)
        return 130
    except (DiffPhongError, OSError) as e:
        if args.debug:
            raise
        message = " ".join(str(e).split()) or type(e).__name__
        print(f"diffphong: error: {message}", file=sys.stderr)
        return EXIT_ERROR
