"""`diffphong render SCENE.toml -o OUT`: render a scene file to an image."""

import argparse
import pathlib
import time

from ._cli import add_render_options, scene_from_args


def arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", type=pathlib.Path, help="the TOML scene file")
    parser.add_argument("-o", "--output", type=pathlib.Path, required=True,
                        help="the image to write: .exr, .hdr, .tif, .png or .jpg (linear floats or sRGB)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output file")
    add_render_options(parser)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ._atomic import check_writable_output
    from ._image_io import check_extension, write_image
    from ._shading import render

    start = time.perf_counter()
    loaded, material, options = scene_from_args(args)
    out = check_writable_output(args.output, force=args.force, inputs=(loaded.path, loaded.mesh_path))
    check_extension(out)
    image = np.asarray(render(loaded.scene, material, **options))
    write_image(out, image)
    h, w = image.shape[:2]
    print(f"wrote {out} ({w}x{h}, {options.get('shading', 'phong')} shading) in {time.perf_counter() - start:.2f} s")
    return 0
