"""diffphong: a jit-compiled, differentiable Phong/Gouraud renderer in JAX.

The render path is a chain of small pure ops, `rasterize -> interpolate -> illuminate`
(the lighting model in structure-of-arrays layout, `_lighting`, shared with the fitter),
and `render` is their composition; scene objects are equinox Modules (JAX pytrees). Importing
the package changes no global state: `enable_compilation_cache()` turns on JAX's persistent
compilation cache when you want it (the command line does).
"""

import pathlib

from ._albedo import Albedo as Albedo, spherical_uv as spherical_uv
from ._camera import Camera as Camera
from ._errors import (
    CameraError as CameraError,
    DiffPhongError as DiffPhongError,
    ImageError as ImageError,
    LightError as LightError,
    MaterialError as MaterialError,
    MeshError as MeshError,
    OptionError as OptionError,
    SceneFileError as SceneFileError,
    check_option as check_option,
)
from ._image_io import (
    ImageData as ImageData,
    linear_to_srgb as linear_to_srgb,
    read_image as read_image,
    read_image_info as read_image_info,
    srgb_to_linear as srgb_to_linear,
    write_image as write_image,
)
from ._math import normalize as normalize
from ._mesh import Mesh as Mesh, face_normals as face_normals, vertex_normals as vertex_normals
from ._mesh_io import load_mesh as load_mesh, load_parts as load_parts, load_uv as load_uv
from ._raster import Fragments as Fragments, rasterize as rasterize
from ._scene import Material as Material, PointLights as PointLights, Scene as Scene
from ._scene_file import LoadedScene as LoadedScene, load_scene as load_scene, save_scene as save_scene
from ._lighting import safe_pow as safe_pow
from ._options import (
    INTERPOLATIONS as INTERPOLATIONS,
    SHADINGS as SHADINGS,
    SPECULARS as SPECULARS,
    RenderOptions as RenderOptions,
)
from ._shading import (
    illuminate as illuminate,
    interpolate as interpolate,
    light_geometry as light_geometry,
    render as render,
    shade as shade,
)

from . import lighting as lighting
from ._budget import (
    DEFAULT_BUDGET as DEFAULT_PROGRAM_BUDGET,
    bounded as bounded,
    bounded_programs as bounded_programs,
    compile_wall_seconds as compile_wall_seconds,
    live_programs as live_programs,
    on_release as on_release,
    program_budget as program_budget,
    programs_created as programs_created,
    release_programs as release_programs,
    set_program_budget as set_program_budget,
)
from ._cache import enable_compilation_cache as enable_compilation_cache
from ._programs import (
    compiler_options as compiler_options,
    exported as exported,
    jit as jit,
    program_cache as program_cache,
    program_dir as program_dir,
)
from ._constants import MAX_PIXELS as MAX_PIXELS
from ._version import __version__ as __version__

DEFAULT_SCENE = pathlib.Path(__file__).resolve().parent / "data" / "default.toml"
"""The bundled default scene (shipped inside the package): `diffphong.load_scene(diffphong.DEFAULT_SCENE)`."""
