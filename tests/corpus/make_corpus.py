"""The bad-input corpus: small broken meshes, images and scene files, and the words their errors must say.

`make_corpus(folder)` writes every file of `MESHES`, `IMAGES`, `SCENES` and `ODD_IMAGES` into `folder`,
with a good mesh (`good.obj`), scene (`good.toml`: 24x24, one white light, a gray material) and a
render of it (`target.exr`) to pair them with. Nothing is committed but this script; run
`python tests/corpus/make_corpus.py OUT` to look at the files.
"""

import pathlib
import struct
import sys
import zlib
from dataclasses import dataclass
from typing import Callable

import numpy as np
import OpenImageIO as oiio
import trimesh

SIZE = 24
GOOD_SCENE = """ambient = 0.2
[mesh]
path = "{mesh}"
[camera]
eye = [0.4, 0.7, 3.0]
target = [0.0, 0.0, 0.0]
fov_y = 40.0
width = {size}
height = {size}
[[lights]]
position = [2.0, 2.5, 3.0]
intensity = 1.0
[material]
ra = 0.3
rd = 0.6
rs = 0.5
h = 12.0
"""


@dataclass(frozen=True)
class Bad:
    """One corpus file: its name, how to make its bytes, and the words one of which its error names.

    `make(folder)` returns the file's bytes (it may read the good files already in `folder`).
    """

    name: str
    make: Callable[[pathlib.Path], bytes]
    words: tuple[str, ...]


def good_scene_text(mesh: str = "good.obj", size: int = SIZE) -> str:
    return GOOD_SCENE.format(mesh=mesh, size=size)


def good_mesh_text() -> str:
    """good.obj: the 80-face icosphere, without normals."""
    return trimesh.exchange.obj.export_obj(_ico(), include_normals=False)


# ---- meshes ----

def _ico() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=1)


def _obj(folder) -> bytes:
    return (folder / "good.obj").read_bytes()


def _ply(binary: bool) -> bytes:
    return trimesh.exchange.ply.export_ply(_ico(), encoding="binary" if binary else "ascii")


def _stl(binary: bool) -> bytes:
    tm = _ico()
    return trimesh.exchange.stl.export_stl(tm) if binary else trimesh.exchange.stl.export_stl_ascii(tm).encode()


def _half(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _garbage(n=2000, seed=0) -> bytes:
    return np.random.default_rng(seed).bytes(n)


TRIANGLE = b"v 0 0 0\nv 1 0 0\nv 0 1 0\n"
PLY_HEADER = (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
              b"element face 1\nproperty list uchar int vertex_indices\nend_header\n")
NO_FACES = ("no faces",)
FINITE = ("finite",)
UNREADABLE = ("cannot read", "no faces")

MESHES = [
    Bad("truncated.obj", lambda f: _half(_obj(f)), UNREADABLE),
    Bad("truncated.ply", lambda f: _half(_ply(True)), UNREADABLE),
    Bad("truncated-header.ply", lambda f: _ply(True)[:60], UNREADABLE),
    Bad("truncated-ascii.ply", lambda f: _half(_ply(False)), UNREADABLE),
    Bad("truncated.stl", lambda f: _half(_stl(True)), UNREADABLE),
    Bad("truncated-ascii.stl", lambda f: _half(_stl(False)), UNREADABLE),
    Bad("garbage.obj", lambda f: _garbage(), UNREADABLE),
    Bad("garbage.ply", lambda f: _garbage(), UNREADABLE),
    Bad("garbage.stl", lambda f: _garbage(), UNREADABLE),
    Bad("empty.obj", lambda f: b"", NO_FACES),
    Bad("empty.ply", lambda f: b"", UNREADABLE),
    Bad("empty.stl", lambda f: b"", NO_FACES),
    Bad("index-too-large.obj", lambda f: TRIANGLE + b"f 1 2 4\n", ("out of range",)),
    Bad("index-too-negative.obj", lambda f: TRIANGLE + b"f -1 -2 -4\n", ("out of range",)),
    Bad("index-zero.obj", lambda f: TRIANGLE + b"f 0 1 2\n", ("out of range",)),
    Bad("index-zero-normal.obj", lambda f: TRIANGLE + b"vn 0 0 1\nf 1//1 2//1 3//0\n", ("out of range",)),
    Bad("index-too-large.ply", lambda f: PLY_HEADER + b"0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n", ("out of range",)),
    # The message quotes the row as the file has it (no NaN made by moving an infinite point).
    Bad("nan.obj", lambda f: b"v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", ("row 0 = [0.0, 0.0, nan]",)),
    Bad("inf.obj", lambda f: b"v 0 0 inf\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", ("row 0 = [0.0, 0.0, inf]",)),
    Bad("overflow.obj", lambda f: b"v 0 0 1e400\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", FINITE),
    Bad("nan.ply", lambda f: PLY_HEADER + b"0 0 nan\n1 0 0\n0 1 0\n3 0 1 2\n", FINITE),
    Bad("nan.stl", lambda f: b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 nan\nvertex 1 0 0\n"
                             b"vertex 0 1 0\nendloop\nendfacet\nendsolid x\n", FINITE),
    Bad("not-a-number.obj", lambda f: b"v 0 0 abc\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", ("cannot read",)),
    Bad("points-only.obj", lambda f: TRIANGLE, NO_FACES),
    Bad("lines-only.obj", lambda f: TRIANGLE + b"l 1 2\nl 2 3\n", NO_FACES),
    Bad("no-faces.ply", lambda f: PLY_HEADER.replace(b"element face 1\nproperty list uchar int vertex_indices\n", b"")
        + b"0 0 0\n1 0 0\n0 1 0\n", NO_FACES),
    Bad("no-faces.stl", lambda f: b"solid x\nendsolid x\n", NO_FACES),
    Bad("huge-count.ply", lambda f: PLY_HEADER.replace(b"vertex 3", b"vertex 1000000000").replace(
        b"format ascii", b"format binary_little_endian") + _garbage(100), UNREADABLE),
    Bad("huge-count.stl", lambda f: b"\0" * 80 + struct.pack("<I", 2**31) + _garbage(100), UNREADABLE),
    Bad("mesh.xyz", lambda f: b"0 0 0\n", ("unsupported mesh format",)),
]


# ---- images ----

def _write_oiio(path: pathlib.Path, pixels: np.ndarray, typedesc: str) -> None:
    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], typedesc)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    if not (out.open(str(path), spec) and out.write_image(np.ascontiguousarray(pixels))):
        raise RuntimeError(f"cannot write {path}: {out.geterror()}")
    out.close()


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_claiming(width: int, height: int, idat: bytes = b"") -> bytes:
    """A PNG with a valid signature and IHDR (correct CRCs) but (almost) no pixel data."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


def _exr_claiming(folder: pathlib.Path, size: int) -> bytes:
    """The target EXR with its data and display windows rewritten to claim `size` x `size` pixels."""
    data = (folder / "target.exr").read_bytes()
    box = struct.pack("<4i", 0, 0, size - 1, size - 1)
    for name in (b"dataWindow\0", b"displayWindow\0"):
        start = data.index(name)
        value = data.index(b"\0", start + len(name)) + 5  # past the type name and the int32 size
        data = data[:value] + box + data[value + 16 :]
    return data


def _image_bytes(folder: pathlib.Path, name: str) -> bytes:
    return (folder / name).read_bytes()


def _five_channels(folder: pathlib.Path) -> bytes:
    path = folder / ".five.exr"
    _write_oiio(path, np.zeros((SIZE, SIZE, 5), np.float32), "float")
    data = path.read_bytes()
    path.unlink()
    return data


IMAGES = [
    Bad("truncated.png", lambda f: _half(_image_bytes(f, "target.png")), ("read error", "end of file")),
    Bad("truncated.exr", lambda f: _half(_image_bytes(f, "target.exr")), ("missing or corrupted",)),
    Bad("truncated-header.exr", lambda f: _image_bytes(f, "target.exr")[:40], ("header",)),
    Bad("signature-only.png", lambda f: _image_bytes(f, "target.png")[:8], ("read error", "end of file")),
    Bad("empty.png", lambda f: b"", ("empty",)),
    Bad("empty.exr", lambda f: b"", ("empty",)),
    Bad("garbage.png", lambda f: _garbage(500, 1), ("not a png",)),
    Bad("garbage.exr", lambda f: _garbage(500, 2), ("not an openexr",)),
    Bad("garbage.jpg", lambda f: _garbage(500, 3), ("jpeg", "not a")),
    Bad("zero-width.png", lambda f: _png_claiming(0, SIZE), ("ihdr", "invalid size")),
    Bad("huge-header.png", lambda f: _png_claiming(100_000, 100_000), ("exceeds", "limit")),
    Bad("huge-header-under-limit.png", lambda f: _png_claiming(16_000, 16_000, zlib.compress(b"\0" * 1000)),
        ("can hold",)),
    Bad("huge-header.exr", lambda f: _exr_claiming(f, 2**30), ("window", "limit")),
    Bad("huge-header-under-limit.exr", lambda f: _exr_claiming(f, 16_384), ("corrupt or malicious",)),
    Bad("five-channels.exr", _five_channels, ("5 channels",)),
    Bad("image.bmp", lambda f: b"BM" + _garbage(100), ("unsupported image format",)),
]
HUGE_IMAGES = [b.name for b in IMAGES if b.name.startswith("huge")]


def _odd(folder: pathlib.Path, name: str, channels: int, typedesc: str) -> bytes:
    """The gray target stored with `channels` channels (alpha 1) as `typedesc` codes or floats."""
    gray = np.load(folder / "target-gray.npy")  # (H, W) linear
    if typedesc == "float" or typedesc == "half":
        values = gray.astype(np.float32)
    else:
        top = np.iinfo(np.dtype(typedesc)).max
        srgb = np.where(gray <= 0.0031308, 12.92 * gray, 1.055 * np.maximum(gray, 0.0031308) ** (1 / 2.4) - 0.055)
        values = np.rint(np.clip(srgb, 0, 1) * top).astype(typedesc)
    one = np.ones_like(values) if typedesc in ("float", "half") else np.full_like(values, np.iinfo(values.dtype).max)
    planes = {1: [values], 2: [values, one], 3: [values] * 3, 4: [values] * 3 + [one]}[channels]
    path = folder / f".odd-{name}"
    _write_oiio(path, np.stack(planes, axis=-1), typedesc)
    data = path.read_bytes()
    path.unlink()
    return data


# Unusual but valid targets (renders of good.toml): read_image makes them (H, W, 3); fit accepts them.
ODD_IMAGES = [
    Bad(name, (lambda f, n=name, c=c, t=t: _odd(f, n, c, t)), ())
    for name, c, t in [
        ("gray.png", 1, "uint8"),
        ("gray-alpha.png", 2, "uint8"),
        ("rgba.png", 4, "uint8"),
        ("rgb16.png", 3, "uint16"),
        ("gray16.png", 1, "uint16"),
        ("gray.exr", 1, "float"),
        ("rgba.exr", 4, "float"),
        ("rgba-half.exr", 4, "half"),
    ]
]


# ---- scene files ----

def _scene(replace: dict[str, str] | None = None, drop: tuple[str, ...] = (), add: str = "") -> Callable:
    """A variant of good.toml: lines starting with a key in `drop` removed, text replaced, `add` appended."""

    def make(folder) -> bytes:
        text = good_scene_text()
        lines = [ln for ln in text.splitlines(keepends=True) if not ln.startswith(drop)] if drop else [text]
        text = "".join(lines)
        for old, new in (replace or {}).items():
            if old not in text:
                raise ValueError(f"{old!r} is not in the good scene")
            text = text.replace(old, new)
        return (text + add).encode()

    return make


SCENES = [
    Bad("empty.toml", lambda f: b"", ("missing required table [mesh]",)),
    Bad("syntax.toml", _scene({"[camera]": "[camera"}), ("toml syntax error",)),
    Bad("duplicate-key.toml", _scene(add="[material]\nra = 0.1\n"), ("toml syntax error",)),
    Bad("binary.toml", lambda f: _garbage(300, 4), ("utf-8", "toml syntax")),
    Bad("missing-camera.toml", _scene(drop=("[camera]", "eye", "target", "fov_y", "width", "height")),
        ("missing required table [camera]",)),
    Bad("missing-width.toml", _scene(drop=("width",)), ("missing required key camera.width",)),
    Bad("missing-mesh-path.toml", _scene(drop=("path",)), ("missing required key mesh.path",)),
    Bad("missing-lights.toml", _scene(drop=("[[lights]]", "position", "intensity")), ("lights",)),
    Bad("missing-light-position.toml", _scene(drop=("position",)), ("lights[0].position",)),
    Bad("missing-material-rd.toml", _scene(drop=("rd",)), ("material.rd",)),
    Bad("width-string.toml", _scene({f"width = {SIZE}": 'width = "big"'}), ("camera.width must be an integer",)),
    Bad("width-bool.toml", _scene({f"width = {SIZE}": "width = true"}), ("camera.width must be an integer",)),
    Bad("width-float.toml", _scene({f"width = {SIZE}": "width = 24.0"}), ("camera.width must be an integer",)),
    Bad("eye-two-numbers.toml", _scene({"eye = [0.4, 0.7, 3.0]": "eye = [0.4, 0.7]"}), ("camera.eye",)),
    Bad("intensity-string.toml", _scene({"intensity = 1.0": 'intensity = "bright"'}), ("lights[0].intensity",)),
    Bad("mesh-not-a-table.toml", _scene({'[mesh]\npath = "good.obj"': 'mesh = "good.obj"'}), ("mesh must be a table",)),
    Bad("lights-a-table.toml", _scene({"[[lights]]": "[lights]"}), ("lights must be an array",)),
    Bad("unknown-top-key.toml", _scene({"ambient = 0.2": "ambient = 0.2\ncolour = 1"}), ("unknown key colour",)),
    Bad("unknown-camera-key.toml", _scene({"fov_y = 40.0": "fov_y = 40.0\nzoom = 2.0"}), ("camera.zoom",)),
    Bad("unknown-table.toml", _scene(add="[extra]\nx = 1\n"), ("unknown key extra",)),
    Bad("unknown-light-key.toml", _scene({"intensity = 1.0": "intensity = 1.0\ncolour = 1.0"}),
        ("lights[0].colour",)),
    Bad("eye-equals-target.toml", _scene({"eye = [0.4, 0.7, 3.0]": "eye = [0.0, 0.0, 0.0]"}), ("eye == target",)),
    Bad("h-below-one.toml", _scene({"h = 12.0": "h = 0.5"}), ("h must be",)),
    Bad("negative-ambient.toml", _scene({"ambient = 0.2": "ambient = -0.2"}), ("ambient",)),
    Bad("shading-toon.toml", _scene(add='[render]\nshading = "toon"\n'), ("render.shading",)),
    Bad("huge-camera.toml", _scene({f"width = {SIZE}\nheight = {SIZE}": "width = 100000\nheight = 100000"}),
        ("more than the limit",)),
    Bad("mesh-missing.toml", _scene({'path = "good.obj"': 'path = "nowhere.obj"'}), ("no such file",)),
    Bad("mesh-nan.toml", _scene({'path = "good.obj"': 'path = "nan.obj"'}), ("finite",)),
    Bad("mesh-truncated.toml", _scene({'path = "good.obj"': 'path = "truncated.ply"'}), UNREADABLE),
]


def make_corpus(folder: pathlib.Path) -> pathlib.Path:
    """Write the good files and every corpus file into `folder` (created); return it."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import diffphong as dp

    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "good.obj").write_text(good_mesh_text())
    (folder / "good.toml").write_text(good_scene_text())
    loaded = dp.load_scene(folder / "good.toml")
    target = np.asarray(dp.render(loaded.scene, loaded.material))
    dp.write_image(folder / "target.exr", target)
    dp.write_image(folder / "target.png", target)
    np.save(folder / "target-gray.npy", target[..., 0])
    for bad in [*MESHES, *IMAGES, *SCENES, *ODD_IMAGES]:
        (folder / bad.name).write_bytes(bad.make(folder))
    return folder


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python tests/corpus/make_corpus.py OUT_FOLDER")
    print(make_corpus(pathlib.Path(sys.argv[1])))
