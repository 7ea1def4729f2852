"""The `diffphong` command line: a static table of subcommands, one project-wide error policy.

Each entry of `COMMANDS` names the module that implements it; that module defines
`arguments(parser)` (declare the command's arguments) and `run(args) -> int` (do the work,
return the exit code). Only the module of the command being run is imported, so `diffphong
render` never loads the fitter, and a module that fails to import is reported with its real
error instead of the command silently disappearing. This is the one place that sees both
`diffphong` and `fitting`.

Exit codes: 0 success; 1 a fit that ran but is not a success; 2 bad input (a
`DiffPhongError` or `OSError`: one line `diffphong: error: ...` on stderr, a traceback only
with `--debug`) or a usage error; 130 interrupted.
"""

import argparse
import importlib
import sys
from typing import NamedTuple

EXIT_ERROR = 2


class Subcommand(NamedTuple):
    """One `diffphong NAME ...` command: its word, one line of help, and its module."""

    name: str
    help: str
    module: str


COMMANDS: tuple[Subcommand, ...] = (
    Subcommand("render", "render a TOML scene to an image file", "diffphong._cli_render"),
    Subcommand("fit", "recover a Phong material from target image(s) of known scene(s)", "fitting._cli_fit"),
    Subcommand("demo", "render the bundled scene with a known material and fit it back", "fitting._cli_demo"),
)


class CommandLoadError(Exception):
    """A subcommand's module could not be imported: an installation problem, not bad input."""


def _selected(argv: list[str]) -> str | None:
    """The subcommand word: the first argument that is not a top-level option."""
    return next((a for a in argv if not a.startswith("-")), None)


def _load(command: Subcommand):
    try:
        return importlib.import_module(command.module)
    except ImportError as e:
        raise CommandLoadError(f"the '{command.name}' command could not be loaded: {type(e).__name__}: {e}") from e


def build_parser(argv: list[str], commands=None) -> tuple[argparse.ArgumentParser, dict]:
    """The parser for `argv`: every command is listed, only the selected one's module is loaded.

    **Returns:** `(parser, modules)`, `modules` mapping the loaded command's name to its module.
    """
    from ._version import __version__

    commands = COMMANDS if commands is None else commands
    parser = argparse.ArgumentParser(prog="diffphong", description="Differentiable Phong rendering in JAX.")
    parser.add_argument("--version", action="version", version=f"diffphong {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    selected, modules = _selected(argv), {}
    for command in commands:
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        # SUPPRESS: an absent --debug after the command must not reset one given before it.
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
        if command.name == selected:
            modules[command.name] = _load(command)
            modules[command.name].arguments(p)
    return parser, modules


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


EXIT_BROKEN_PIPE = 141


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's flush at exit raises no second BrokenPipeError."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def main(argv: list[str] | None = None, commands=None) -> int:
    """Run `diffphong` with `argv` (default `sys.argv[1:]`) and return the exit code (see the module doc)."""
    from ._errors import DiffPhongError

    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    try:
        parser, modules = build_parser(argv, commands)
    except CommandLoadError as e:
        if debug:
            raise
        print(f"diffphong: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_ERROR
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version and usage errors: argparse has printed them
        return e.code if isinstance(e.code, int) else EXIT_ERROR
    from ._cache import enable_compilation_cache
    from ._programs import program_cache

    # The command line's choice; importing the library changes no jax.config. The same folder
    # keeps traced programs and parsed meshes, so a fresh process neither re-traces nor imports trimesh.
    folder = enable_compilation_cache()
    try:
        with program_cache(folder):
            return modules[args.command].run(args)
    except KeyboardInterrupt:
        print("diffphong: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of stdout went away (`| head -1`): quiet, as other Unix tools, whose
        # SIGPIPE death the shell reports as 128 + 13. Outputs were written before any print.
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except (DiffPhongError, OSError) as e:
        if args.debug:
            raise
        print(f"diffphong: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_ERROR


# ---- argument helpers shared by the commands that take a scene file ----

def _numbers(text: str, what: str, count: int) -> list[float]:
    """`count` comma-separated numbers from `text`, or the `argparse` error "expected {what}; got ..."."""
    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        values = []
    if len(values) != count:
        raise argparse.ArgumentTypeError(f"expected {what}; got {text!r}")
    return values


def material_arg(text: str):
    """`argparse` type of `--material`/`--init`: four numbers `ra,rd,rs,h`."""
    return _numbers(text, "four numbers ra,rd,rs,h, e.g. 0.2,0.6,0.5,30", 4)


def attenuation_arg(text: str):
    """`argparse` type of `--attenuation`: three numbers `kc,kl,kq`."""
    return _numbers(text, "three numbers kc,kl,kq, e.g. 0,0,1 (inverse square)", 3)


def with_attenuation(scene, values):
    """`scene` with every light's attenuation set to `--attenuation`'s `values` `(kc, kl, kq)`."""
    import numpy as np

    from ._scene import PointLights, Scene

    lights = option_value("--attenuation", lambda: PointLights(
        scene.lights.position, scene.lights.intensity, np.asarray(values, np.float64)))
    return Scene(scene.mesh, scene.camera, lights, scene.ambient)


def add_render_options(parser: argparse.ArgumentParser) -> None:
    """Declare `--shading`, `--specular`, `--interpolation`, `--two-sided`, `--shadows`, `--width`, `--height`,
    `--attenuation` and `--material`, each overriding the scene file (defaults `None`: use the file's)."""
    from ._constants import INTERPOLATIONS, SHADINGS, SPECULARS

    g = parser.add_argument_group("rendering (overrides the scene file)")
    g.add_argument("--shading", choices=SHADINGS, help="shading model (file's [render], else phong)")
    g.add_argument("--specular", choices=SPECULARS, help="specular term: R.E (phong) or N.H (blinn)")
    g.add_argument("--interpolation", choices=INTERPOLATIONS, help="attribute interpolation")
    g.add_argument("--two-sided", action="store_true", default=None, help="light back faces too")
    g.add_argument("--shadows", action="store_true", default=None, help="cast shadows (the mesh blocks its lights)")
    g.add_argument("--width", type=int, metavar="W", help="image width in pixels")
    g.add_argument("--height", type=int, metavar="H", help="image height in pixels")
    g.add_argument("--attenuation", type=attenuation_arg, metavar="KC,KL,KQ",
                   help="every light's falloff 1/(kc + kl d + kq d^2), e.g. 0,0,1 (else the file's; default 1,0,0: none)")
    g.add_argument("--material", type=material_arg, metavar="RA,RD,RS,H",
                   help="gray material coefficients, e.g. 0.2,0.6,0.5,30 (else the file's [material])")


def option_value(flag: str, make):
    """`make()`, with a project error's message prefixed by the flag that caused it."""
    from ._errors import DiffPhongError

    try:
        return make()
    except DiffPhongError as e:
        raise type(e)(f"{flag}: {e}") from e


def scene_from_args(args: argparse.Namespace):
    """Load `args.scene` and apply the options of `add_render_options`.

    **Returns:** `(loaded, material, options)`: the `LoadedScene` with its camera resized as asked,
    the material (`--material`, else the file's) and the `RenderOptions` (the file's `[render]`
    overridden by the command line).

    **Raises:** `DiffPhongError` for a bad file or if there is no material at all.
    """
    import numpy as np

    from ._camera import Camera
    from ._constants import MAX_PIXELS
    from ._errors import DiffPhongError
    from ._scene import Material, Scene
    from ._scene_file import load_scene

    loaded = load_scene(args.scene)
    scene = loaded.scene
    if args.attenuation is not None:
        scene = with_attenuation(scene, args.attenuation)
        loaded = loaded._replace(scene=scene)
    if args.width is not None or args.height is not None:
        c = scene.camera
        width = c.width if args.width is None else args.width
        height = c.height if args.height is None else args.height
        if width > 0 and height > 0 and width * height > MAX_PIXELS:
            raise DiffPhongError(f"--width/--height: {width}x{height} is more than the limit of {MAX_PIXELS} pixels")
        camera = option_value("--width/--height", lambda: Camera(
            c.eye, c.target, c.up, c.fov_y, width, height, c.projection, c.ortho_height, c.near))
        loaded = loaded._replace(scene=Scene(scene.mesh, camera, scene.lights, scene.ambient))
    if args.material is not None:
        material = option_value("--material", lambda: Material(*(np.float64(v) for v in args.material)))
    elif loaded.material is not None:
        material = loaded.material
    else:
        raise DiffPhongError(f"{loaded.path}: no [material] in the scene file; pass --material RA,RD,RS,H")
    return loaded, material, render_options(loaded.options, args)


def render_options(file_options, args: argparse.Namespace) -> dict:
    """The scene file's `[render]` options (a `RenderOptions`), overridden by those given on the
    command line, as keyword arguments (the fitter's options may also be `"auto"`)."""
    options = file_options.as_dict()
    for key in options:
        if getattr(args, key) is not None:
            options[key] = getattr(args, key)
    return options
