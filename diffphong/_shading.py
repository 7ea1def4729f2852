"""The Phong illumination model, attribute interpolation, and the three shading modes.

    I = Ia ra + sum_i Ii (rd max(L_i.N, 0) + rs max(R_i.E, 0)^h),   R_i = 2 (N.L_i) N - L_i

with the specular term zero wherever N.L_i <= 0. Products are element-wise over RGB.
"""

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._camera import expand, normalize
from ._errors import check_option
from ._mesh import face_normals
from ._raster import Fragments, rasterize
from ._scene import Material, PointLights, Scene

SHADINGS = ("flat", "gouraud", "phong")
SPECULARS = ("phong", "blinn")
INTERPOLATIONS = ("perspective", "screen")


def safe_pow(x: Array, h: Array) -> Array:
    """`x^h` for `x >= 0`, `h >= 1`, with finite values and gradients at `x = 0` (there: 0)."""
    positive = x > 0
    return jnp.where(positive, jnp.exp(h * jnp.log(jnp.where(positive, x, 1))), 0)


def light_geometry(
    position: Float[Array, "*B 3"],
    normal: Float[Array, "*B 3"],
    view: Float[Array, "*B 3"],
    lights: PointLights,
    specular: Literal["phong", "blinn"] = "phong",
) -> tuple[Float[Array, "*B M"], Float[Array, "*B M"]]:
    """The material-independent terms of the model at points, per light.

    **Arguments:**

    - `position`, `normal` (unit), `view` (unit E, towards the viewer): `(..., 3)`.
    - `lights`: the `M` point lights.
    - `specular`: `"phong"` uses `max(R.E, 0)`, `"blinn"` uses `max(N.H, 0)` with
      `H = normalize(L + E)` (OpenGL's fixed-function lighting).

    **Returns:** `(n_dot_l, base)`, each `(..., M)`: `N.L_i` (unclamped) and the base of
    the specular power, `max(R_i.E, 0)` or `max(N.H_i, 0)`, set to 0 where `N.L_i <= 0`.
    """
    to_light = normalize(expand(lights.position, position.ndim + 1) - position[..., None, :])  # (..., M, 3)
    n = normal[..., None, :]
    n_dot_l = jnp.sum(n * to_light, axis=-1)
    e = view[..., None, :]
    if specular == "phong":
        mirror = 2 * n_dot_l[..., None] * n - to_light
        base = jnp.sum(mirror * e, axis=-1)
    else:
        base = jnp.sum(n * normalize(to_light + e), axis=-1)
    base = jnp.where(n_dot_l > 0, jnp.maximum(base, 0), 0)
    return n_dot_l, base


def phong(
    n_dot_l: Float[Array, "*B M"],
    base: Float[Array, "*B M"],
    lights: PointLights,
    ambient: Float[Array, "3"],
    material: Material,
) -> Float[Array, "*B 3"]:
    """Combine the geometric terms of `light_geometry` with a material into RGB intensities."""
    diffuse = jnp.maximum(n_dot_l, 0) @ lights.intensity
    spec = safe_pow(base, material.h) @ lights.intensity
    nd = diffuse.ndim
    return expand(ambient * material.ra, nd) + expand(material.rd, nd) * diffuse + expand(material.rs, nd) * spec


def illuminate(
    position: Float[Array, "*B 3"],
    normal: Float[Array, "*B 3"],
    view: Float[Array, "*B 3"],
    scene: Scene,
    material: Material,
    specular: Literal["phong", "blinn"] = "phong",
) -> Float[Array, "*B 3"]:
    """The Phong model at points with unit `normal` and unit `view` direction E: `(..., 3)` RGB."""
    n_dot_l, base = light_geometry(position, normal, view, scene.lights, specular)
    return phong(n_dot_l, base, scene.lights, scene.ambient, material)


def interpolate(
    attr: Float[Array, "V C"],
    fragments: Fragments,
    faces: Int[Array, "F 3"],
    interpolation: Literal["perspective", "screen"] = "perspective",
) -> Float[Array, "H W C"]:
    """Interpolate per-vertex attributes at every pixel with the fragments' barycentrics.

    `"perspective"` is perspective-correct (as OpenGL); `"screen"` is linear in pixel
    coordinates, which is exactly the seed's scanline rule: along the edges
    `IA = [I1 (ys - y2) + I2 (y1 - ys)] / (y1 - y2)` (and `IB` alike), then along the
    scanline `IQ = [IA (xB - xQ) + IB (xQ - xA)] / (xB - xA)`. Background pixels are 0.
    """
    check_option("interpolation", interpolation, INTERPOLATIONS)
    bary = fragments.bary if interpolation == "perspective" else fragments.bary_screen
    corner = attr[faces[jnp.maximum(fragments.face_id, 0)]]  # (H, W, 3, C)
    return jnp.sum(bary[..., None] * corner, axis=-2)


def front_facing(scene: Scene) -> Bool[Array, "F"]:
    """Whether each face's geometric normal points towards the viewer."""
    v, f = scene.mesh.vertices, scene.mesh.faces
    centroid = jnp.mean(v[f], axis=1)
    return jnp.sum(face_normals(v, f) * scene.camera.view_direction(centroid), axis=-1) > 0


def _pixel_facing(scene: Scene, fragments: Fragments) -> Bool[Array, "H W"]:
    return front_facing(scene)[jnp.maximum(fragments.face_id, 0)]


@eqx.filter_jit
def shade(
    fragments: Fragments,
    scene: Scene,
    material: Material,
    shading: Literal["flat", "gouraud", "phong"] = "phong",
    specular: Literal["phong", "blinn"] = "phong",
    interpolation: Literal["perspective", "screen"] = "perspective",
    two_sided: bool = False,
) -> Float[Array, "H W 3"]:
    """Shade rasterised fragments with the Phong model.

    **Arguments:**

    - `fragments`: from `rasterize(scene)`.
    - `scene`, `material`: lights, ambient `Ia` and the material `(ra, rd, rs, h)`.
    - `shading`: `"flat"` (the model at each face centroid with the face normal),
      `"gouraud"` (the model at the vertices with vertex normals, the intensity
      interpolated) or `"phong"` (position and normal interpolated, the normal
      renormalised, the model per pixel).
    - `specular`: `"phong"` (`R.E`) or `"blinn"` (`N.H`, OpenGL).
    - `interpolation`: `"perspective"` (default) or `"screen"` (the seed's scanlines).
    - `two_sided`: flip the normal of faces seen from behind (OpenGL's
      `GL_LIGHT_MODEL_TWO_SIDE`); one-sided by default, as OpenGL.

    **Returns:** `(H, W, 3)` linear RGB, unclamped, 0 on the background.
    """
    check_option("shading", shading, SHADINGS)
    check_option("specular", specular, SPECULARS)
    check_option("interpolation", interpolation, INTERPOLATIONS)
    mesh, camera = scene.mesh, scene.camera
    covered = fragments.mask[..., None]
    if shading == "flat":
        v, f = mesh.vertices, mesh.faces
        centroid = jnp.mean(v[f], axis=1)
        normal = face_normals(v, f)
        if two_sided:
            normal = jnp.where(front_facing(scene)[:, None], normal, -normal)
        colour = illuminate(centroid, normal, camera.view_direction(centroid), scene, material, specular)
        image = colour[jnp.maximum(fragments.face_id, 0)]
    elif shading == "gouraud":
        v, n = mesh.vertices, mesh.vertex_normals
        view = camera.view_direction(v)
        colour = illuminate(v, n, view, scene, material, specular)
        image = interpolate(colour, fragments, mesh.faces, interpolation)
        if two_sided:
            back = interpolate(illuminate(v, -n, view, scene, material, specular), fragments, mesh.faces, interpolation)
            image = jnp.where(_pixel_facing(scene, fragments)[..., None], image, back)
    else:
        attr = jnp.concatenate([mesh.vertices, mesh.vertex_normals], axis=-1)
        both = interpolate(attr, fragments, mesh.faces, interpolation)
        position, normal = both[..., :3], normalize(both[..., 3:])
        if two_sided:
            normal = jnp.where(_pixel_facing(scene, fragments)[..., None], normal, -normal)
        image = illuminate(position, normal, camera.view_direction(position), scene, material, specular)
    return jnp.where(covered, image, 0)


@eqx.filter_jit
def render(
    scene: Scene,
    material: Material,
    shading: Literal["flat", "gouraud", "phong"] = "phong",
    specular: Literal["phong", "blinn"] = "phong",
    interpolation: Literal["perspective", "screen"] = "perspective",
    two_sided: bool = False,
    cull_backfaces: bool = False,
    backend: Literal["auto", "compiled", "jax"] = "auto",
) -> Float[Array, "H W 3"]:
    """`shade(rasterize(scene), scene, material, ...)`: an `(H, W, 3)` linear image.

    Differentiable with respect to the material, the lights, and (inside faces) vertex
    positions and the camera. Jit-compiled (`equinox.filter_jit`: the option strings are
    static); calls with same-shaped scenes reuse one compilation. `backend` is passed to
    `rasterize` (`"auto"`, `"compiled"` or `"jax"`).
    """
    fragments = rasterize(scene, backend=backend, cull_backfaces=cull_backfaces)
    return shade(fragments, scene, material, shading, specular, interpolation, two_sided)
