"""TOML scene files: a mesh, a camera, point lights, ambient light, and optionally a material and
render options.

The format (`ambient` is a top-level key, so it comes before the first table):

```toml
ambient = 0.1                   # optional, default 0; scalar or RGB
ambient_sigma = 0.02            # optional: how well `ambient` is known, a prior where a fit frees it
attenuation = [1.0, 0.0, 0.0]   # optional: every light's falloff 1 / (kc + kl d + kq d^2), default
                                # [1, 0, 0] (none); [0, 0, 1] is the inverse-square law

[mesh]
path = "../meshes/sphere.obj"   # relative to this file
crease_angle = 30.0             # optional, degrees
normalize = false               # optional: center and scale to the unit sphere

[camera]
eye = [0.0, 0.4, 3.2]
target = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]            # optional
fov_y = 40.0                    # optional, degrees (perspective), default 45
width = 256
height = 256
projection = "perspective"      # optional; or "orthographic" with ortho_height
ortho_height = 2.0              # optional, world units (orthographic)
near = 0.001                    # optional

[[lights]]                      # one table per point light, at least one
position = [2.0, 2.0, 3.0]
intensity = [1.0, 0.9, 0.8]     # optional, default 1; scalar or RGB
position_sigma = 0.1            # optional: how well the position is known (scalar or per axis), and
intensity_sigma = 0.05          #   the intensity (scalar or RGB): priors where a fit frees them

[[lights]]
position = [-3.0, 1.0, 1.0]
intensity = 0.4
attenuation = [0.0, 0.0, 1.0]   # optional: this light's own [kc, kl, kq], over the top-level one

[material]                      # optional; ra and rd required, rs default 0, h default 1
ra = 0.3                        # each of ra, rd, rs: scalar or RGB
rd = [0.6, 0.4, 0.3]
rs = 0.5
h = 40.0

# [material.albedo]             # optional, in place of material.rd: rd varies over the surface
# texture = "spot.png"          #   an image, relative to this file, read by read_image (an 8-bit
#                               #   file is sRGB-decoded to linear), sampled as Albedo.texture does
# uv = "mesh"                   #   "mesh" (default): the mesh file's own texture coordinates
#                               #   (load_uv); "spherical": spherical_uv's longitude and latitude
# wrap = "repeat"               #   or "clamp"
# ambient = false               #   true: ra follows the map, ra(x) = ra * rd(x) (GL_MODULATE)

[render]                        # optional; each key optional
shading = "phong"               # "flat", "gouraud" or "phong"
specular = "phong"              # "phong" or "blinn"
interpolation = "perspective"   # "perspective" or "screen"
two_sided = false
shadows = false                 # cast shadows: the mesh blocks its lights (default false)
```

The `*_sigma` keys say how well a value is measured: `fitting.fit(..., free=...)` takes each as the
prior `value +- sigma` of that parameter where it is free (`LoadedScene.priors`), and ignores it
where it is not. `save_scene` writes a scene file back, with other lights, ambient or material.

Every problem raises `SceneFileError` with a message that starts with the file's path and names the
key (`camera.width`, `lights[1].position`); errors from the constructors (`MeshError`,
`CameraError`, ...) are re-raised as `SceneFileError` with the path and table prefixed.
"""

import os
import pathlib
import tomllib
from typing import NamedTuple

import numpy as np

from ._albedo import Albedo
from ._camera import Camera
from ._constants import INTERPOLATIONS, MAX_PIXELS, PROJECTIONS, SHADINGS, SPECULARS
from ._errors import DiffPhongError, SceneFileError, check_option
from ._mesh_io import load_mesh
from ._options import RenderOptions
from ._scene import Material, PointLights, Scene, attenuation_problem

_KEYS = {
    "": ("ambient", "ambient_sigma", "attenuation", "mesh", "camera", "lights", "material", "render"),
    "mesh": ("path", "crease_angle", "normalize"),
    "camera": ("eye", "target", "up", "fov_y", "width", "height", "projection", "ortho_height", "near"),
    "lights": ("position", "intensity", "attenuation", "position_sigma", "intensity_sigma"),
    "material": ("ra", "rd", "rs", "h", "albedo"),
    "material.albedo": ("texture", "uv", "wrap", "ambient"),
    "render": ("shading", "specular", "interpolation", "two_sided", "shadows"),
}
_RENDER_CHOICES = {"shading": SHADINGS, "specular": SPECULARS, "interpolation": INTERPOLATIONS}


class LoadedScene(NamedTuple):
    """What `load_scene` returns.

    **Fields:**

    - `scene`: the `Scene` (mesh, camera, lights, ambient).
    - `material`: the file's `[material]`, or `None` if it has none.
    - `options`: the file's `[render]` as a `RenderOptions` (defaults for keys it leaves out),
      for `render(scene, material, options)` and `fitting.fit(..., **options.as_dict())`.
    - `path`: the scene file.
    - `mesh_path`: the mesh file it names, resolved against the scene file's folder.
    - `priors`: the file's `*_sigma` keys as `fitting.fit`'s `priors` (`{"lights[0].position": sigma,
      "ambient": sigma, ...}`, sigma a `(3,)` array; centred on the file's values).
    - `texture_path`: the image `[material.albedo]` names, resolved like `mesh_path`, or `None`.
    """

    scene: Scene
    material: Material | None
    options: RenderOptions
    path: pathlib.Path
    mesh_path: pathlib.Path
    priors: dict = {}
    texture_path: pathlib.Path | None = None


class _Reader:
    """Typed access to the tables of one file, every error prefixed with its path."""

    def __init__(self, path: pathlib.Path):
        self.path = path

    def error(self, message: str) -> SceneFileError:
        return SceneFileError(f"{self.path}: {message}")

    def table(self, data: dict, name: str, required: bool) -> dict | None:
        """The table `name` of `data`, its keys checked against `_KEYS`."""
        if name not in data:
            if required:
                raise self.error(f"missing required table [{name}]")
            return None
        table = data[name]
        if not isinstance(table, dict):
            raise self.error(f"{name} must be a table [{name}], got {_describe(table)}")
        self.check_keys(table, name, _KEYS[name])
        return table

    def check_keys(self, table: dict, where: str, valid) -> None:
        unknown = [k for k in table if k not in valid]
        if unknown:
            place = "the top level" if not where else where if "[" in where else f"[{where}]"
            names = ", ".join(f"{where}.{k}" if where else k for k in unknown)
            raise self.error(f"unknown key {names} in {place}; valid: {', '.join(valid)}")

    def get(self, table: dict, where: str, key: str, kind, default=None, required: bool = False):
        """`table[key]` checked by `kind` (one of the `_as_*` functions below)."""
        name = f"{where}.{key}" if where else key
        if key not in table:
            if required:
                raise self.error(f"missing required key {name}")
            return default
        value = table[key]
        try:
            return kind(value)
        except TypeError as e:
            raise self.error(f"{name} must be {e}, got {_describe(value)}") from None

    def option(self, table: dict, where: str, key: str, valid) -> str | None:
        """`table[key]`, a string that must be one of `valid`, or `None` if absent."""
        value = self.get(table, where, key, _string)
        if value is not None:
            _build(self, f"{where}.{key}:", lambda: check_option(key, value, valid))
        return value


def _describe(value) -> str:
    if isinstance(value, dict):
        return "a table"
    return f"{type(value).__name__} {value!r}"


def _number(value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError("a number")
    return float(value)


def _vector3(value) -> list[float]:
    if not isinstance(value, list) or len(value) != 3:
        raise TypeError("a list of 3 numbers")
    try:
        return [_number(v) for v in value]
    except TypeError:
        raise TypeError("a list of 3 numbers") from None


def _rgb(value) -> list[float]:
    try:
        return [_number(value)] * 3
    except TypeError:
        pass
    try:
        return _vector3(value)
    except TypeError:
        raise TypeError("a number or an RGB list of 3 numbers") from None


def _sigma(value) -> list[float]:
    """A prior's width: a positive number, or a list of 3 positive numbers."""
    values = _rgb(value) if not isinstance(value, list) else _vector3(value)
    if not all(v > 0 and np.isfinite(v) for v in values):
        raise TypeError("a positive number or a list of 3 positive numbers")
    return values


def _integer(value) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError("an integer")
    return value


def _boolean(value) -> bool:
    if not isinstance(value, bool):
        raise TypeError("true or false")
    return value


def _string(value) -> str:
    if not isinstance(value, str):
        raise TypeError("a string")
    return value


def _build(reader: _Reader, where: str, make):
    """`make()`, with a constructor's error re-raised as a `SceneFileError` naming `where`."""
    try:
        return make()
    except DiffPhongError as e:
        raise reader.error(f"{where} {e}" if where else str(e)) from e


def _read_toml(path: pathlib.Path) -> dict:
    reader = _Reader(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise reader.error(f"cannot read the scene file ({e.strerror or e})") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise reader.error(f"not a UTF-8 text file ({e.reason} at byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise reader.error(f"TOML syntax error: {e}") from None


def load_scene(path: str | os.PathLike) -> LoadedScene:
    """Read a TOML scene file (the format is in this module's docstring).

    **Arguments:**

    - `path`: the `.toml` file. The mesh path inside it is relative to the file's folder.

    **Returns:**

    A `LoadedScene` `(scene, material, options, path, mesh_path)`.

    **Raises:** `SceneFileError`, its message starting with `path`, for a missing or unreadable
    file, a TOML syntax error (with its line), a missing required table or key, an unknown key (the
    valid ones listed), a value of the wrong type or shape, an invalid option, or anything the
    `Mesh`, `Camera`, `PointLights`, `Scene` or `Material` constructors reject.
    """
    path = pathlib.Path(path)
    r = _Reader(path)
    data = _read_toml(path)
    r.check_keys(data, "", _KEYS[""])

    m = r.table(data, "mesh", required=True)
    mesh_path = path.parent / r.get(m, "mesh", "path", _string, required=True)
    crease = r.get(m, "mesh", "crease_angle", _number)
    mesh = as_read = _build(r, "[mesh]", lambda: load_mesh(mesh_path, crease_angle=crease))
    if r.get(m, "mesh", "normalize", _boolean, default=False):
        mesh = mesh.normalized()

    c = r.table(data, "camera", required=True)
    kinds = {"eye": _vector3, "target": _vector3, "up": _vector3, "fov_y": _number, "width": _integer,
             "height": _integer, "ortho_height": _number, "near": _number}
    required = ("eye", "target", "width", "height")
    camera_args = {k: r.get(c, "camera", k, kind, required=k in required) for k, kind in kinds.items()}
    camera_args["projection"] = r.option(c, "camera", "projection", PROJECTIONS)
    camera_args = {k: v for k, v in camera_args.items() if v is not None}
    width, height = camera_args["width"], camera_args["height"]
    if width > 0 and height > 0 and width * height > MAX_PIXELS:
        # Caught here: the renderer's int32 pixel indices overflow long before memory runs out.
        raise r.error(f"camera.width x camera.height = {width}x{height} is more than the limit of {MAX_PIXELS} pixels")
    camera = _build(r, "[camera]", lambda: Camera(**camera_args))

    lights = data.get("lights")
    if lights is None:
        raise r.error("no [[lights]]: at least one point light is required")
    if not isinstance(lights, list) or not lights or not all(isinstance(t, dict) for t in lights):
        raise r.error(f"lights must be an array of tables [[lights]], got {_describe(lights)}")
    every = r.get(data, "", "attenuation", _vector3, default=[1.0, 0.0, 0.0])
    problem = attenuation_problem(np.array(every))
    if problem:
        raise r.error(f"attenuation {problem}")
    positions, intensities, attenuations, priors = [], [], [], {}
    for i, light in enumerate(lights):
        where = f"lights[{i}]"
        r.check_keys(light, where, _KEYS["lights"])
        positions.append(r.get(light, where, "position", _vector3, required=True))
        intensities.append(r.get(light, where, "intensity", _rgb, default=[1.0] * 3))
        for key in ("position", "intensity"):
            sigma = r.get(light, where, f"{key}_sigma", _sigma)
            if sigma is not None:
                priors[f"{where}.{key}"] = np.array(sigma)
        attenuations.append(r.get(light, where, "attenuation", _vector3, default=every))
        problem = attenuation_problem(np.array(attenuations[-1]))
        if problem:
            raise r.error(f"{where}.attenuation {problem}")
    point_lights = _build(r, "[lights]", lambda: PointLights(
        np.array(positions), np.array(intensities), np.array(attenuations)))

    ambient = r.get(data, "", "ambient", _rgb, default=[0.0] * 3)
    sigma = r.get(data, "", "ambient_sigma", _sigma)
    if sigma is not None:
        priors["ambient"] = np.array(sigma)
    scene = _build(r, "", lambda: Scene(mesh, camera, point_lights, np.array(ambient)))

    material, texture_path = None, None
    t = r.table(data, "material", required=False)
    if t is not None:
        ra = r.get(t, "material", "ra", _rgb, required=True)
        if "albedo" in t:
            if "rd" in t:
                raise r.error("material.rd and [material.albedo] are both given: the albedo map is rd; give one")
            rd, texture_path = _albedo(r, t["albedo"], mesh_path, as_read, mesh)
        else:
            rd = np.array(r.get(t, "material", "rd", _rgb, required=True))
        rs = r.get(t, "material", "rs", _rgb, default=[0.0] * 3)
        h = r.get(t, "material", "h", _number, default=1.0)
        material = _build(r, "[material]", lambda: Material(np.array(ra), rd, np.array(rs), h))

    options = {}
    t = r.table(data, "render", required=False)
    if t is not None:
        options = {key: r.option(t, "render", key, valid) for key, valid in _RENDER_CHOICES.items()}
        options["two_sided"] = r.get(t, "render", "two_sided", _boolean)
        options["shadows"] = r.get(t, "render", "shadows", _boolean)
        options = {k: v for k, v in options.items() if v is not None}
    return LoadedScene(scene, material, RenderOptions(**options), path, mesh_path, priors, texture_path)


UVS = ("mesh", "spherical")


def _albedo(r: _Reader, table, mesh_path: pathlib.Path, as_read, mesh) -> tuple[Albedo, pathlib.Path]:
    """`[material.albedo]`: the texture it names over the mesh's coordinates, and the image's path."""
    from ._albedo import spherical_uv
    from ._image_io import read_image
    from ._mesh_io import load_uv

    where = "material.albedo"
    if not isinstance(table, dict):
        raise r.error(f"{where} must be a table [{where}], got {_describe(table)}")
    r.check_keys(table, where, _KEYS[where])
    image_path = r.path.parent / r.get(table, where, "texture", _string, required=True)
    uv = r.option(table, where, "uv", UVS) or "mesh"
    wrap = r.get(table, where, "wrap", _string, default="repeat")
    ambient = r.get(table, where, "ambient", _boolean, default=False)
    image = _build(r, f"{where}.texture:", lambda: read_image(image_path))
    # The file's coordinates are checked against the mesh as read (before `normalize` moves it).
    if uv == "spherical":
        corners = spherical_uv(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    else:
        try:
            corners = load_uv(mesh_path, as_read)
        except DiffPhongError as e:
            raise r.error(f"{where}.uv = \"mesh\": {e} (uv = \"spherical\" projects the mesh instead)") from e
    albedo = _build(r, f"[{where}]", lambda: Albedo.texture(image, corners, wrap=wrap, ambient=ambient))
    return albedo, image_path


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))  # the shortest text that reads back to the same double
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) for v in np.asarray(value).tolist()) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to a scene file")


def _toml_text(data: dict) -> str:
    """`data` (a scene file's tables, as `tomllib` reads them) as TOML text."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, (dict, list)) or
             (isinstance(v, list) and not any(isinstance(x, dict) for x in v))]
    for name, value in data.items():
        tables = [value] if isinstance(value, dict) else value if isinstance(value, list) and value and all(
            isinstance(x, dict) for x in value) else []
        for table in tables:
            lines += ["", f"[[{name}]]" if isinstance(value, list) else f"[{name}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
            for sub, inner in ((k, v) for k, v in table.items() if isinstance(v, dict)):  # [material.albedo]
                lines += ["", f"[{name}.{sub}]", *(f"{k} = {_toml_value(v)}" for k, v in inner.items())]
    return "\n".join(lines) + "\n"


def save_scene(path: str | os.PathLike, loaded: LoadedScene, scene: Scene | None = None,
               material: Material | None = None, *, force: bool = False, texture: str | os.PathLike | None = None,
               uv: str | None = None) -> pathlib.Path:
    """Write the scene file `loaded` came from to `path`, with the lights and ambient of `scene` and the
    `[material]` `material` where given (e.g. a fit's `result.scene` and `result.material`).

    A `material` whose rd is a texture (`Albedo.texture`) is written as `[material.albedo]`: `texture` is
    the image file that holds its texels (e.g. `result.albedo_images()[0]` written with `write_image`),
    `uv` how its coordinates are made (`"mesh"` or `"spherical"`; default the source file's, else
    `"mesh"`); other albedo kinds have no scene-file form.

    Everything else is the source file's (the mesh and its options, the camera, the render options,
    the `*_sigma` keys; not its comments); the mesh path (and a `[material.albedo]` texture's, where `material`
    does not replace it) is rewritten relative to `path`'s folder, and numbers are
    written so that `load_scene(path)` reads back the same values. The file is written atomically and
    an existing `path` is kept unless `force`; it may not be the source file itself.

    **Returns:** `path`.
    """
    from ._atomic import check_writable_output, write_text_atomic

    path = pathlib.Path(path)
    albedo = material.rd if material is not None and isinstance(material.rd, Albedo) else None
    if albedo is not None and (albedo.kind != "texture" or texture is None):
        raise SceneFileError(f"{path}: a scene file holds a uniform material or a texture named by its image; this"
                             f" material's rd is " + (f"a map of {albedo.kind}" if albedo.kind != "texture" else
                                                      "a texture, and no texture= names the image holding it"))
    if uv is not None:
        check_option("uv", uv, UVS)
    check_writable_output(path, force=force, inputs=[loaded.path, loaded.mesh_path,
                                                     *([loaded.texture_path] if loaded.texture_path else []),
                                                     *([texture] if texture is not None else [])])
    data = _read_toml(loaded.path)
    source_uv = data.get("material", {}).get("albedo", {}).get("uv", "mesh") if isinstance(data.get("material"), dict) else "mesh"
    data["mesh"] = {**data["mesh"], "path": os.path.relpath(loaded.mesh_path.resolve(), path.resolve().parent)}
    if scene is not None:
        lights = scene.lights
        if lights.position.shape[0] != len(data["lights"]):
            raise SceneFileError(f"{path}: the scene has {lights.position.shape[0]} light(s), its source file"
                                 f" {loaded.path} {len(data['lights'])}")
        for table, p, i, a in zip(data["lights"], np.asarray(lights.position), np.asarray(lights.intensity),
                                  np.asarray(lights.attenuation)):
            table.update(position=p, intensity=i, attenuation=a)
        data.pop("attenuation", None)  # each light's own now
        data["ambient"] = np.asarray(scene.ambient)
    if albedo is not None:
        data["material"] = {k: np.asarray(getattr(material, k)) for k in ("ra", "rs")} | {"h": float(material.h)} | {
            "albedo": {"texture": os.path.relpath(pathlib.Path(texture).resolve(), path.resolve().parent),
                       "uv": uv or source_uv, "wrap": albedo.wrap, "ambient": albedo.ambient}}
    elif material is not None:
        data["material"] = {k: np.asarray(getattr(material, k)) for k in ("ra", "rd", "rs")} | {"h": float(material.h)}
    elif loaded.texture_path is not None:  # the file's texture, named relative to the new file
        data["material"]["albedo"]["texture"] = os.path.relpath(loaded.texture_path.resolve(), path.resolve().parent)
    # The top-level keys first: TOML reads a key after a table as the table's.
    top = {k: v for k, v in data.items() if not isinstance(v, dict) and not (isinstance(v, list) and v and isinstance(v[0], dict))}
    write_text_atomic(path, f"# written by diffphong from {loaded.path.name}\n" + _toml_text({**top, **{
        k: v for k, v in data.items() if k not in top}}))
    return path
