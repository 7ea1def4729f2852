"""`diffphong fit TARGET ... --scene SCENE.toml ...`: recover a material from target images.

Exit codes: 0 when the fit is a success; 1 when it ran but is not a success (the summary and
the JSON say why; the fitted image is then written only with `--force-output`); 2 for bad
input, before any work is done and with nothing written.
"""

import argparse
import pathlib

from diffphong._cli import attenuation_arg, material_arg, option_value, render_options, with_attenuation

EXIT_NOT_A_SUCCESS = 1


def arguments(parser: argparse.ArgumentParser) -> None:
    from diffphong import INTERPOLATIONS, SHADINGS, SPECULARS

    from ._fit import LOSSES, SOLVERS
    from ._model import MODELS

    parser.add_argument("targets", nargs="+", type=pathlib.Path, metavar="TARGET", help="target image(s)")
    parser.add_argument("--scene", action="append", type=pathlib.Path, required=True,
                        help="TOML scene of the target (one, or one per target, in order)")
    parser.add_argument("--shading", choices=SHADINGS + ("auto",), help="default: the scene file's, else phong")
    parser.add_argument("--specular", choices=SPECULARS + ("auto",), help="default: the scene file's, else phong")
    parser.add_argument("--interpolation", choices=INTERPOLATIONS)
    parser.add_argument("--two-sided", action="store_true", default=None)
    parser.add_argument("--shadows", nargs="?", const=True, default=None, choices=(True, "auto"), metavar="auto",
                        help="cast shadows: the mesh blocks its lights; '--shadows auto' adds them only where the"
                        " fit without them does not explain the target (default: the scene file's, else off)")
    parser.add_argument("--attenuation", type=attenuation_arg, metavar="KC,KL,KQ",
                        help="every light's falloff 1/(kc + kl d + kq d^2) (default: the scene file's, else none)")
    parser.add_argument("--model", choices=MODELS + ("auto",), default="auto",
                        help="material model (default auto: the ladder diffuse, gray, rgb-white-specular, rgb, "
                        "chosen by BIC: no more parameters than the image supports)")
    parser.add_argument("--solver", choices=SOLVERS, default="lm")
    parser.add_argument("--loss", choices=LOSSES, default="l2")
    parser.add_argument("--mask", type=pathlib.Path, action="append", help="mask image(s): pixels > 0 count")
    parser.add_argument("--init", type=material_arg, metavar="RA,RD,RS,H", help="start (default: data-driven)")
    parser.add_argument("--max-steps", type=int, default=256)
    parser.add_argument("--starts", type=int, default=1, help="multi-start: number of starts (default 1)")
    parser.add_argument("--edges", choices=("auto", "exclude", "keep"), default="auto",
                        help="pixels whose footprint may cross a silhouette or occluding edge (default auto: left out"
                             " where the target is antialiased)")
    parser.add_argument("--tolerance", type=float, default=None, metavar="FRACTION",
                        help="systematic residual (fraction of the target's peak) below which no misfit is called"
                             " (default 1e-3)")
    parser.add_argument("--free", metavar="NAMES",
                        help="scene parameters fitted with the material, comma-separated: lights.position,"
                             " lights.intensity, lights[i].position, lights[i].intensity, ambient (default none);"
                             " the scene file's *_sigma keys are their priors")
    parser.add_argument("--prior", action="append", type=prior_arg, metavar="NAME=SIGMA",
                        help="a prior: the free parameter NAME is the scene file's value +- SIGMA (one number, or"
                             " three comma-separated); over the file's *_sigma key")
    parser.add_argument("--scene-out", type=pathlib.Path, metavar="SCENE.toml",
                        help="write the scene file with the fitted lights and material (only for a successful"
                             " fit, unless --force-output)")
    parser.add_argument("--albedo", choices=("parts", "vertices", "texture", "auto"),
                        help="fit an albedo map with uniform ra, rs and h: one colour per part of the mesh file (OBJ"
                             " usemtl groups, glTF primitives), per vertex, or a texture (the scene file's"
                             " [material.albedo], else a gray one of --albedo-size over the mesh's --uv); auto: the"
                             " ladder uniform, parts, texture (those the files have), climbed only as far as the target"
                             " needs (default: one uniform material)")
    parser.add_argument("--albedo-size", type=texture_size_arg, default=(256, 256), metavar="N|WxH",
                        help="texels of the fitted texture where the scene file names none (default 256)")
    parser.add_argument("--uv", choices=("mesh", "spherical"), default="mesh",
                        help="texture coordinates where the scene file names no texture: the mesh file's own"
                             " (default) or a spherical projection (diffphong.spherical_uv)")
    parser.add_argument("--albedo-out", type=pathlib.Path, metavar="ALBEDO",
                        help="write the fitted map: a texture as three images (ALBEDO, ALBEDO-stderr, ALBEDO-mask:"
                             " 1 where the data determine a texel), or any map as .npz (only for a successful fit,"
                             " unless --force-output)")
    parser.add_argument("--json", type=pathlib.Path, help="write the result as JSON (also when the fit fails)")
    parser.add_argument("--render", type=pathlib.Path, metavar="FITTED",
                        help="write the fitted image(s) (only for a successful fit, unless --force-output)")
    parser.add_argument("--force", action="store_true", help="overwrite existing output files")
    parser.add_argument("--force-output", action="store_true",
                        help="write the --render image(s), --albedo-out and --scene-out even when the fit is not a"
                             " success")
    parser.add_argument("--float32", action="store_true", help="fit in float32 (default float64)")
    parser.add_argument("--verbose", action="store_true", help="print one line per iteration")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress line on stderr (shown for fits over a second, on a terminal)")


def prior_arg(text: str) -> tuple[str, list[float]]:
    """`argparse` type of `--prior`: `NAME=SIGMA`, SIGMA one number or three comma-separated."""
    name, eq, sigma = text.partition("=")
    try:
        values = [float(v) for v in sigma.split(",")]
    except ValueError:
        values = []
    if not eq or not name.strip() or len(values) not in (1, 3):
        raise argparse.ArgumentTypeError(f"expected NAME=SIGMA, e.g. lights[0].position=0.1; got {text!r}")
    return name.strip(), values


def texture_size_arg(text: str) -> tuple[int, int]:
    """`argparse` type of `--albedo-size`: `N` (N x N texels) or `WxH`, each from 1 to 8192."""
    parts = text.lower().split("x")
    try:
        size = [int(v) for v in parts]
    except ValueError:
        size = []
    if len(size) == 1:
        size *= 2
    if len(size) != 2 or not all(1 <= v <= 8192 for v in size):
        raise argparse.ArgumentTypeError(f"expected N or WxH, each from 1 to 8192 texels, e.g. 256 or 512x256; got {text!r}")
    return size[1], size[0]  # (Ht, Wt)


def _albedo_template(args, loaded):
    """`fit`'s `albedo`: the scene file's texture where it names one, else a gray map of `--albedo`'s kind."""
    import numpy as np

    import diffphong as dp

    from ._problem import FitError

    if args.albedo is None:
        if args.albedo_out is not None:
            raise FitError("--albedo-out writes a fitted albedo map: give --albedo parts, vertices, texture or auto")
        return None
    if args.scene_out and (args.albedo_out is None or args.albedo_out.suffix.lower() == ".npz"):
        raise FitError("--scene-out with --albedo names the fitted texture's image in the scene file: give --albedo-out"
                       " an image path (.exr or .tif) beside it")
    first = loaded[0]
    mesh = first.scene.mesh
    named = first.material is not None and isinstance(first.material.rd, dp.Albedo)
    if args.albedo == "auto":  # the rungs the files allow, coarse to fine
        rungs = [r for r in (_parts_template(first, mesh, "auto"),
                             _texture_template(args, first, mesh, named, required=False)) if r is not None]
        if not rungs:
            raise FitError(f"--albedo auto: {first.mesh_path} has one part and no texture coordinates, and the scene"
                           " file names no texture: give --uv spherical for a texture rung, or fit --albedo vertices")
        return rungs
    if args.albedo == "vertices":
        return dp.Albedo.vertices(np.full((mesh.vertices.shape[0], 3), 0.5))
    if args.albedo == "parts":
        template = _parts_template(first, mesh, "parts")
        if template is None:
            raise FitError(f"--albedo parts: {first.mesh_path} has one part (no usemtl groups or primitives to"
                           " tell apart): a uniform material is its only part map")
        return template
    return _texture_template(args, first, mesh, named)


def _parts_template(first, mesh, flag: str):
    """A gray map of the mesh file's parts (`load_parts`), or `None` where the file has one part."""
    import numpy as np

    import diffphong as dp

    from ._problem import FitError

    labels = dp.load_parts(first.mesh_path)
    if labels.size != mesh.faces.shape[0]:
        raise FitError(f"--albedo {flag}: {first.mesh_path} has {labels.size} faces in its parts, the scene's mesh"
                       f" {mesh.faces.shape[0]}")
    return None if labels.max() == 0 else dp.Albedo.parts(labels, np.full((labels.max() + 1, 3), 0.5))


def _texture_template(args, first, mesh, named, required: bool = True):
    """The scene file's texture, or a gray one of `--albedo-size` over `--uv`; `None` where the mesh file has no
    texture coordinates and a texture is not `required` (the ladder then has no texture rung)."""
    import numpy as np

    import diffphong as dp

    from ._problem import FitError

    if named:
        return first.material.rd
    if args.uv == "spherical":
        uv = dp.spherical_uv(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    else:
        try:
            uv = dp.load_uv(first.mesh_path)
        except dp.MeshError as e:
            if not required:
                return None
            raise FitError(f"--albedo texture: {e}; --uv spherical projects the mesh instead") from None
        if uv.shape[0] != mesh.faces.shape[0]:
            raise FitError(f"--albedo texture: {first.mesh_path} has {uv.shape[0]} faces with texture coordinates,"
                           f" the scene's mesh {mesh.faces.shape[0]}")
    return dp.Albedo.texture(np.full(args.albedo_size + (3,), 0.5), uv)


def _free_and_priors(args, loaded) -> tuple:
    """`fit`'s `free` and `priors` from `--free`, `--prior` and the scene file's `*_sigma` keys (those
    of free parameters), checked: a bad name or sigma is an error before any work."""
    if not args.free and not args.prior:
        return (), None
    from ._lights import blocks_of, priors_of
    from ._problem import FitError

    scene = loaded[0].scene
    blocks = blocks_of(args.free or "", scene)
    if not blocks:
        raise FitError("--prior names a parameter, but --free none: name the parameters to fit in --free")
    names = {b.name for b in blocks}
    priors = {name: sigma for name, sigma in loaded[0].priors.items() if name in names}
    priors.update(dict(args.prior or []))
    priors_of(priors, blocks, scene)
    return args.free, priors


def _outputs(path: pathlib.Path | None, n: int) -> list[pathlib.Path]:
    if path is None:
        return []
    return [path] if n == 1 else [path.with_name(f"{path.stem}-{i}{path.suffix}") for i in range(n)]


ALBEDO_IMAGES = (".exr", ".tif", ".tiff")


def check_albedo_image(path: pathlib.Path) -> None:
    """Raise `ImageError` unless `path` is a float image format a map is written to."""
    import diffphong as dp

    if path.suffix.lower() not in ALBEDO_IMAGES:
        raise dp.ImageError(f"{path}: an albedo map's images are float files ({', '.join(ALBEDO_IMAGES)}), or give .npz:"
                            " an 8-bit, JPEG or RGBE file would round its standard errors and clip its values")


def albedo_paths(path: pathlib.Path) -> list[pathlib.Path]:
    """The three images of a texture written to `path`: values, standard errors, mask."""
    return [path, *(path.with_name(f"{path.stem}-{part}{path.suffix}") for part in ("stderr", "mask"))]


def write_albedo(path: pathlib.Path, result, *, force: bool) -> list[pathlib.Path]:
    """A map fit's outputs: a texture as `albedo_paths(path)` (`FitResult.albedo_images`), or any map as one
    `.npz` of `values` `(K, 3)`, `stderr` (NaN where not determined) and `determined` `(K,)`; written
    atomically, existing files kept unless `force`. Returns the paths written."""
    import io

    import numpy as np

    import diffphong as dp
    from diffphong._atomic import atomic_write, check_writable_output

    if path.suffix.lower() == ".npz":
        check_writable_output(path, force=force)
        buffer = io.BytesIO()
        np.savez(buffer, values=np.asarray(result.albedo.values), stderr=np.asarray(result.albedo_stderr),
                 determined=np.asarray(result.albedo_determined))
        with atomic_write(path) as tmp:
            tmp.write_bytes(buffer.getvalue())
        return [path]
    check_albedo_image(path)
    paths = albedo_paths(path)
    for out in paths:
        check_writable_output(out, force=force)
    for out, image in zip(paths, result.albedo_images()):
        dp.write_image(out, image)
    return paths


def _albedo_outputs(path: pathlib.Path | None, albedo) -> list[pathlib.Path]:
    """The files `--albedo-out` writes (`write_albedo`), its format checked first."""
    if path is None:
        return []

    if path.suffix.lower() == ".npz":
        return [path]
    check_albedo_image(path)
    kinds = [a.kind for a in albedo] if isinstance(albedo, list) else [albedo.kind]
    if "texture" not in kinds:
        from ._problem import FitError

        raise FitError(f"--albedo-out {path}: a map of {kinds[-1]} is no image; give a .npz path")
    return albedo_paths(path)


def _albedo_written(args, result) -> str:
    """Write `--albedo-out` where there is a map that its format holds and the fit allows; say what happened."""
    out = args.albedo_out
    if result.albedo is None:
        return f"not written: {out} (the ladder ended at a uniform material: no map)"
    if result.albedo.kind != "texture" and out.suffix.lower() != ".npz":
        return f"not written: {out} (the ladder ended at a map of {result.albedo.kind}, which is no image: give a .npz path)"
    if not (result.success or args.force_output):
        return f"not written: {out} (the fit is not a success; --force-output writes it anyway)"
    return "\n".join(f"wrote {p}" for p in write_albedo(out, result, force=args.force))


def _as_flags(text: str) -> str:
    """The library's hints in the command line's own terms: `shading='auto'` -> `--shading auto`."""
    import re

    text = text.replace("shadows=True", "--shadows")
    return re.sub(r"\b(model|shading|specular|solver|starts|init|tolerance)=(?:'([\w.-]+)'|([\w.-]+))",
                  lambda m: f"--{m.group(1)} {m.group(2) or m.group(3)}", re.sub(r"\((init|starts)=\)", r"(--\1)", text))


def run(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    import diffphong as dp
    from diffphong._atomic import check_writable_output, write_text_atomic
    from diffphong._image_io import check_extension

    from . import fit  # the bounded entry point, which also counts the compile time it reports

    loaded = [dp.load_scene(s) for s in args.scene]
    if args.attenuation is not None:
        loaded = [s._replace(scene=with_attenuation(s.scene, args.attenuation)) for s in loaded]
    inputs = [*args.targets, *args.scene, *(args.mask or []), *(s.mesh_path for s in loaded),
              *(s.texture_path for s in loaded if s.texture_path is not None)]
    outs = _outputs(args.render, len(args.targets))
    albedo = _albedo_template(args, loaded)
    maps = _albedo_outputs(args.albedo_out, albedo)
    written = [*outs, *([args.json] if args.json else []), *([args.scene_out] if args.scene_out else []), *maps]
    if len({p.resolve() for p in written}) < len(written):
        raise dp.DiffPhongError("--json, --render, --scene-out and --albedo-out name the same file: give each output"
                                " its own path")
    free, priors = _free_and_priors(args, loaded)
    for out in written:
        check_writable_output(out, force=args.force, inputs=inputs)
    for out in outs:
        check_extension(out)
    init = None if args.init is None else option_value("--init", lambda: dp.Material(*args.init))
    from ._progress import progress

    label = "diffphong: fitting"  # model selection adds the candidate it is fitting: "gray (2 of 4)"
    # --verbose prints its own line per iteration: a progress line would interleave with it.
    with progress(label, enabled=not (args.quiet or args.verbose)):
        result = fit(
            [str(t) for t in args.targets], [s.scene for s in loaded], model=args.model, solver=args.solver,
            loss=args.loss, init=init, mask=[str(m) for m in args.mask] if args.mask else None,
            max_steps=args.max_steps, starts=args.starts, verbose=args.verbose, tolerance=args.tolerance, edges=args.edges,
            free=free, priors=priors, **({"albedo": albedo} if albedo is not None else {}),
            **render_options(loaded[0].options, args),
        )
    # Every output is written before anything is printed: a closed stdout must not cost the JSON.
    notes = []
    if args.json:
        write_text_atomic(args.json, result.to_json() + "\n")
        notes.append(f"wrote {args.json}")
    if outs and (result.success or args.force_output):
        for out, image in zip(outs, result.images()):
            dp.write_image(out, image)
            notes.append(f"wrote {out}")
    elif outs:
        notes.append(f"not written: {', '.join(map(str, outs))} (the fit is not a success; --force-output writes it anyway)")
    if maps:
        notes.append(_albedo_written(args, result))
    textured = result.albedo is not None and result.albedo.kind == "texture"
    if args.scene_out and args.albedo is not None and not textured:
        notes.append(f"not written: {args.scene_out} (the fit ended at " + ("a uniform material" if result.albedo is None
                     else f"a map of {result.albedo.kind}") + ", not the texture --albedo-out names)")
    elif args.scene_out and result.material is not None and (result.success or args.force_output):
        texture = dict(texture=args.albedo_out, uv=None if loaded[0].texture_path else args.uv) if textured else {}
        dp.save_scene(args.scene_out, loaded[0], result.scene, result.material, force=args.force, **texture)
        notes.append(f"wrote {args.scene_out}")
    elif args.scene_out:
        notes.append(f"not written: {args.scene_out} (the fit is not a success; --force-output writes it anyway)")
    print(_as_flags(result.summary()))
    for line in notes:
        print(line)
    return 0 if result.success else EXIT_NOT_A_SUCCESS
