"""Attribute interpolation and the three shading modes, on the lighting model of `_lighting`.

    I = Ia ra + sum_i Ii w_i (rd max(L_i.N, 0) + rs max(R_i.E, 0)^h),   R_i = 2 (N.L_i) N - L_i

with the specular term zero wherever N.L_i <= 0 and `w_i` light i's falloff
`1 / (kc + kl d + kq d^2)` at the shaded point (1 by default). Products are element-wise over RGB.
Internally pixels (and vertices, faces) lie along the last axis: `(C, P)`, as `_lighting`.
"""

from typing import Literal

import equinox as eqx
import numpy as np
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._budget import bounded
from ._camera import Camera
from ._errors import MaterialError, OptionError, check_option
from ._albedo import Albedo, evaluate
from ._lighting import combine, falloff, geometry, light_terms, radiance, safe_pow, unit  # noqa: F401 (safe_pow: re-exported)
from ._mesh import face_normals
from ._visibility import lifted_visibility, visibility
from ._options import (  # noqa: F401
    INTERPOLATIONS,
    SHADINGS,
    SPECULARS,
    RenderOptions,
    resolve_options,
)
from ._raster import Fragments, _face_id, face_interpolant, interpolate_faces, pixel_rays
from ._scene import Material, PointLights, Scene


def _flat(x: Float[Array, "*B 3"]) -> Float[Array, "3 P"]:
    return x.reshape(-1, 3).T


def light_geometry(
    position: Float[Array, "*B 3"],
    normal: Float[Array, "*B 3"],
    view: Float[Array, "*B 3"],
    lights: PointLights,
    specular: Literal["phong", "blinn"] = "phong",
) -> tuple[Float[Array, "*B M"], Float[Array, "*B M"]]:
    """The material-independent terms of the model at points, per light (`_lighting.geometry`).

    **Arguments:**

    - `position`, `normal` (unit), `view` (unit E, towards the viewer): `(..., 3)`.
    - `lights`: the `M` point lights.
    - `specular`: `"phong"` uses `max(R.E, 0)`, `"blinn"` uses `max(N.H, 0)` with
      `H = normalize(L + E)` (OpenGL's fixed-function lighting).

    **Returns:** `(n_dot_l, base)`, each `(..., M)`: `N.L_i` (unclamped) and the base of
    the specular power, `max(R_i.E, 0)` or `max(N.H_i, 0)`, set to 0 where `N.L_i <= 0`.
    The lights' distance falloff is a separate factor: `diffphong.lighting.falloff`.
    """
    batch = position.shape[:-1]
    n_dot_l, base = geometry(_flat(position), _flat(normal), _flat(view), lights.position, specular)
    return n_dot_l.T.reshape(batch + (-1,)), base.T.reshape(batch + (-1,))


def illuminate(
    position: Float[Array, "*B 3"],
    normal: Float[Array, "*B 3"],
    view: Float[Array, "*B 3"],
    scene: Scene,
    material: Material,
    specular: Literal["phong", "blinn"] = "phong",
) -> Float[Array, "*B 3"]:
    """The Phong model at points with unit `normal` and unit `view` direction E: `(..., 3)` RGB
    (each light's falloff included)."""
    m = material
    if isinstance(m.rd, Albedo):
        raise MaterialError("illuminate takes a uniform material: an albedo map needs each point's face and"
                            " barycentrics (shade or render)")
    n_dot_l, base, weight = _point_terms(_flat(position), _flat(normal), _flat(view), scene.lights, specular)
    colour = radiance(n_dot_l, base, scene.lights.intensity, scene.ambient, m.ra, m.rd, m.rs, m.h, weight)
    return colour.T.reshape(position.shape)


def pixel_samples(
    fragments: Fragments, interpolation: Literal["perspective", "screen"] = "perspective"
) -> tuple[Int[Array, "P"], Float[Array, "3 P"]]:
    """Every pixel's face (0 on the background) and barycentrics, row-major: `(P,)`, `(3, P)`."""
    bary = fragments.bary if interpolation == "perspective" else fragments.bary_screen
    return jnp.maximum(fragments.face_id, 0).reshape(-1), bary.reshape(-1, 3).T


def interpolate_points(
    attr: Float[Array, "C V"], faces: Int[Array, "F 3"], face: Int[Array, "P"], bary: Float[Array, "3 P"]
) -> Float[Array, "C P"]:
    """`sum_k bary_k attr[:, faces[face, k]]`: per-vertex attributes `(C, V)` at `P` points.

    One gather per triangle corner brings all `C` attributes at once; gathering the three
    corners separately, not as one `(P, 3, C)` block, is ~10x faster on CPU (measured).
    """
    out = jnp.zeros((attr.shape[0], face.shape[0]), jnp.result_type(attr, bary))
    for k in range(3):
        vertex = jnp.take(faces[:, k], face, mode="clip")
        out = out + bary[k][None] * jnp.take(attr, vertex, axis=1, mode="clip")
    return out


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
    face, bary = pixel_samples(fragments, interpolation)
    return interpolate_points(attr.T, faces, face, bary).T.reshape(fragments.face_id.shape + (-1,))


def view_points(camera: Camera, points: Float[Array, "3 P"]) -> Float[Array, "3 P"]:
    """`camera.view_direction` for points along the last axis: unit E towards the viewer, `(3, P)`."""
    if camera.projection == "perspective":
        return unit(camera.eye[:, None] - points)
    _, _, forward = camera.frame()
    return jnp.broadcast_to(-forward[:, None], points.shape)


def front_facing(scene: Scene) -> Bool[Array, "F"]:
    """Whether each face's geometric normal points towards the viewer."""
    v, f = scene.mesh.vertices, scene.mesh.faces
    centroid = jnp.mean(v[f], axis=1)
    return jnp.sum(face_normals(v, f) * scene.camera.view_direction(centroid), axis=-1) > 0


def _point_terms(position, normal, view, lights: PointLights, specular, shadow=None) -> tuple:
    """`(n_dot_l, base, weight)` `(M, P)` at points `(3, P)`: `geometry`, and each light's weight there (its
    `falloff`, times its visibility where `shadow` is given). The three are what the model needs of a
    point besides the material.

    `shadow`: `None` (no shadows), or `(visible, covered)`: `visible(active)` the lights' visibility
    `(M, P)` (`diffphong._visibility`) with rays cast where `active`: the light faces the normal (and
    the point is `covered` `(P,)`, unless that is `None`).
    """
    n_dot_l, base = geometry(position, normal, view, lights.position, specular)
    weight = falloff(position, lights.position, lights.attenuation)
    if shadow is not None:
        weight = weight * _seen(shadow, n_dot_l)
    return n_dot_l, base, weight


def _seen(shadow: tuple, n_dot_l) -> Float[Array, "M P"]:
    """`shadow`'s visibility `(M, P)` (`_point_terms`), its rays cast where the light faces the normal."""
    visible, covered = shadow
    return visible(n_dot_l > 0 if covered is None else (n_dot_l > 0) & covered[None])


def _point_shadow(scene: Scene, face, bary, flip, covered, backend: str) -> tuple:
    """`_point_terms`' shadow of Phong shading's points: faces `face`, barycentrics `bary`, lifted off their
    face (normals negated where `flip`: shaded from behind)."""
    m, lights = scene.mesh, scene.lights
    flip = jnp.zeros(face.shape, bool) if flip is None else flip

    def visible(active):
        return lifted_visibility(face, bary, flip, lights.position, m.vertices, m.vertex_normals, m.faces, active, backend)

    return visible, covered


def _given(visible) -> tuple:
    """`_point_terms`' shadow from a visibility `(M, P)` computed beforehand."""
    return (lambda active: visible), None


def _face_frame(scene: Scene, options: RenderOptions) -> tuple:
    """Flat shading's points: the face centroids `(3, F)` and face normals `(3, F)` (towards the camera where
    `options.two_sided`)."""
    v, f = scene.mesh.vertices, scene.mesh.faces
    centroid = jnp.mean(v[f], axis=1)
    normal = face_normals(v, f)
    if options.two_sided:
        normal = jnp.where(front_facing(scene)[:, None], normal, -normal)
    return centroid.T, normal.T


def _face_shadow(scene: Scene, centroid, backend: str) -> tuple:
    f = scene.mesh.faces
    own = jnp.arange(f.shape[0], dtype=jnp.int32)
    return (lambda active: visibility(centroid, scene.lights.position, scene.mesh.vertices, f, own, active, backend)), None


def face_geometry(scene: Scene, options: RenderOptions, backend: str = "auto", visible=None) -> tuple[Float[Array, "M F"], ...]:
    """Flat shading's terms `(n_dot_l, base, weight)`: `geometry` and the lights' falloff (and, with
    `options.shadows`, visibility from the centroid, its own face skipped) at each face centroid,
    with the face normal. `backend`: the visibility's (`diffphong._visibility.visibility`); `visible`
    `(M, F)`: the visibility computed beforehand (`face_visibility`), used instead."""
    centroid, normal = _face_frame(scene, options)
    shadow = None
    if options.shadows:
        shadow = _face_shadow(scene, centroid, backend) if visible is None else _given(visible)
    return _point_terms(centroid, normal, view_points(scene.camera, centroid), scene.lights, options.specular, shadow)


def _vertex_shadow(scene: Scene, backend: str) -> tuple:
    v = scene.mesh.vertices
    none = jnp.full(v.shape[:1], -1, jnp.int32)
    return (lambda active: visibility(v.T, scene.lights.position, v, scene.mesh.faces, none, active, backend)), None


def vertex_geometry(scene: Scene, options: RenderOptions, flip: bool = False, backend: str = "auto", visible=None):
    """Gouraud shading's terms `(n_dot_l, base, weight)` at the vertices, with the vertex normals (negated
    if `flip`): the seed computes Gouraud intensities at the vertices, falloff (and, with
    `options.shadows`, visibility from the vertex) included; `visible` `(M, V)`: the visibility computed
    beforehand (`vertex_visibility`), used instead."""
    v, n = scene.mesh.vertices.T, scene.mesh.vertex_normals.T
    shadow = None
    if options.shadows:
        shadow = _vertex_shadow(scene, backend) if visible is None else _given(visible)
    return _point_terms(v, -n if flip else n, view_points(scene.camera, v), scene.lights, options.specular, shadow)


def _cast(position, normal, view, scene: Scene, specular, shadow) -> Float[Array, "M P"]:
    """The visibility `_point_terms` multiplies by, on its own: rays where the light faces the normal."""
    return _seen(shadow, geometry(position, normal, view, scene.lights.position, specular)[0])


def face_visibility(scene: Scene, options: RenderOptions, backend: str = "auto") -> Float[Array, "M F"]:
    """The visibility `(M, F)` by which `face_geometry` (with `options.shadows`) multiplies its weights."""
    centroid, normal = _face_frame(scene, options)
    return _cast(centroid, normal, view_points(scene.camera, centroid), scene, options.specular,
                 _face_shadow(scene, centroid, backend))


def vertex_visibility(scene: Scene, options: RenderOptions, flip: bool = False, backend: str = "auto") -> Float[Array, "M V"]:
    """The visibility `(M, V)` by which `vertex_geometry` (with `options.shadows`) multiplies its weights."""
    v, n = scene.mesh.vertices.T, scene.mesh.vertex_normals.T
    return _cast(v, -n if flip else n, view_points(scene.camera, v), scene, options.specular, _vertex_shadow(scene, backend))


def _point_frame(scene: Scene, face, bary, options: RenderOptions, facing) -> tuple:
    """Phong shading's interpolated position and unit normal `(3, P)` at the points, and which of them
    are shaded from behind (`None` unless `options.two_sided`; their normals negated)."""
    mesh = scene.mesh
    attr = jnp.concatenate([mesh.vertices, mesh.vertex_normals], axis=-1).T  # (6, V)
    both = interpolate_points(attr, mesh.faces, face, bary)
    position, normal = both[:3], unit(both[3:])
    flip = None
    if options.two_sided:
        facing = front_facing(scene) if facing is None else facing
        flip = ~facing[face]
        normal = jnp.where(flip[None], -normal, normal)
    return position, normal, flip


def point_frame(
    scene: Scene, face: Int[Array, "P"], bary: Float[Array, "3 P"], options: RenderOptions, facing=None
) -> tuple[Float[Array, "3 P"], ...]:
    """What `point_geometry` lights at `P` pixels, apart from the lights: the interpolated position,
    the unit normal (negated where a two-sided face is shaded from behind) and the unit view
    direction, `(3, P)` each. `point_terms` lights them; computed once, they serve any lights."""
    position, normal, _ = _point_frame(scene, face, bary, options, facing)
    return position, normal, view_points(scene.camera, position)


def point_terms(position, normal, view, lights: PointLights, specular, visible=None) -> tuple[Float[Array, "M P"], ...]:
    """`point_geometry`'s `(n_dot_l, base, weight)` from `point_frame`'s `(position, normal, view)` and
    `lights`; `visible` `(M, P)`: with shadows, the visibility there (`point_visibility`)."""
    return _point_terms(position, normal, view, lights, specular, None if visible is None else _given(visible))


def point_geometry(
    scene: Scene, face: Int[Array, "P"], bary: Float[Array, "3 P"], options: RenderOptions, facing=None,
    covered=None, backend: str = "auto", visible=None,
) -> tuple[Float[Array, "M P"], ...]:
    """Phong shading's terms `(n_dot_l, base, weight)` at `P` pixels: position and normal interpolated,
    the normal renormalised, the falloff at the interpolated position.

    `facing`: `front_facing(scene)`, where the caller has it (two-sided shading reads it). With
    `options.shadows`, visibility from each point lifted off its face (`diffphong._visibility.lifted`,
    towards the side it is shaded from), its own face skipped, cast where `covered` `(P,)` (default all);
    or `visible` `(M, P)`, the same computed beforehand (`point_visibility`), e.g. once for many tiles.
    """
    position, normal, flip = _point_frame(scene, face, bary, options, facing)
    shadow = None
    if options.shadows:
        shadow = _point_shadow(scene, face, bary, flip, covered, backend) if visible is None else _given(visible)
    return _point_terms(position, normal, view_points(scene.camera, position), scene.lights, options.specular, shadow)


def point_visibility(
    scene: Scene, face: Int[Array, "P"], bary: Float[Array, "3 P"], options: RenderOptions, facing=None,
    covered=None, backend: str = "auto",
) -> Float[Array, "M P"]:
    """The lights' visibility `(M, P)` by which `point_geometry` (with `options.shadows`) multiplies its
    weights, on its own: one call casts every point's rays (one grid per light), where `point_geometry`
    called tile by tile would build the grids again for each tile."""
    position, normal, flip = _point_frame(scene, face, bary, options, facing)
    return _cast(position, normal, view_points(scene.camera, position), scene, options.specular,
                 _point_shadow(scene, face, bary, flip, covered, backend))


@eqx.filter_jit
def shade(
    fragments: Fragments,
    scene: Scene,
    material: Material,
    options: RenderOptions | str | None = None,
    specular: Literal["phong", "blinn"] | None = None,
    interpolation: Literal["perspective", "screen"] | None = None,
    two_sided: bool | None = None,
    *,
    shading: Literal["flat", "gouraud", "phong"] | None = None,
    shadows: bool | None = None,
    backend: Literal["auto", "compiled", "jax"] = "auto",
) -> Float[Array, "H W 3"]:
    """Shade rasterised fragments with the Phong model.

    **Arguments:**

    - `fragments`: from `rasterize(scene)`.
    - `scene`, `material`: lights, ambient `Ia` and the material `(ra, rd, rs, h)`.
    - `options`: a `RenderOptions`; or give its fields as keywords (defaults: `"phong"`
      shading, `"phong"` specular, `"perspective"` interpolation, one-sided). A keyword
      that contradicts `options` raises `OptionError`. A shading name in its place keeps
      the older positional order `shade(fragments, scene, material, shading, specular,
      interpolation, two_sided)` working.
    - `shading`: `"flat"` (the model at each face centroid with the face normal),
      `"gouraud"` (the model at the vertices with vertex normals, the intensity
      interpolated) or `"phong"` (position and normal interpolated, the normal
      renormalised, the model per pixel).
    - `specular`: `"phong"` (`R.E`) or `"blinn"` (`N.H`, OpenGL).
    - `interpolation`: `"perspective"` (default) or `"screen"` (the seed's scanlines).
    - `two_sided`: flip the normal of faces seen from behind (OpenGL's
      `GL_LIGHT_MODEL_TWO_SIDE`); one-sided by default, as OpenGL.
    - `shadows`: cast shadows (`RenderOptions.shadows`; off by default). Visibility is tested per
      pixel for Phong shading, at the vertices for Gouraud, at the face centroid for flat
      (`diffphong._visibility`), by the compiled kernel or the pure-JAX path as `backend` says.

    **Returns:** `(H, W, 3)` linear RGB, unclamped, 0 on the background.
    """
    opts = resolve_options(options, shading=shading, specular=specular, interpolation=interpolation, two_sided=two_sided,
                           shadows=shadows)
    m = _checked(material, scene)
    face, bary = pixel_samples(fragments, opts.interpolation)
    if opts.shading == "flat":
        at = _material_at(m, scene, "faces")
        lit = jnp.take(_light(face_geometry(scene, opts, backend), scene, m, at), face, axis=1, mode="clip")
    elif opts.shading == "gouraud":
        faces, at = scene.mesh.faces, _material_at(m, scene, "vertices")
        lit = interpolate_points(_light(vertex_geometry(scene, opts, backend=backend), scene, m, at), faces, face, bary)
        if opts.two_sided:
            back = _light(vertex_geometry(scene, opts, flip=True, backend=backend), scene, m, at)
            lit = jnp.where(front_facing(scene)[face][None], lit, interpolate_points(back, faces, face, bary))
    else:
        at = _material_at(m, scene, "pixels", face, bary)
        lit = _light(point_geometry(scene, face, bary, opts, covered=fragments.mask.reshape(-1), backend=backend), scene, m, at)
    image = lit if at is not None else _modulate(lit, scene, m, face, bary)
    image = jnp.where(fragments.mask.reshape(1, -1), image, 0)
    return image.T.reshape(fragments.face_id.shape + (3,))


def _checked(material: Material, scene: Scene) -> Material:
    """`material`, its albedo map (if any) checked against the scene's mesh."""
    if isinstance(material.rd, Albedo):
        material.rd.check(scene.mesh.vertices.shape[0], scene.mesh.faces.shape[0])
    return material


def _material_at(material: Material, scene: Scene, points: str, face=None, bary=None) -> tuple | None:
    """`(ra, rd)` at the points where a shading mode evaluates the model (`"pixels"` given by `face`, `bary`;
    `"vertices"`; `"faces"`' centroids), each `(3,)` or `(3, N)`; `None` where an albedo map is not known
    there but multiplies the light per pixel (`_modulate`; see `diffphong._albedo`)."""
    m, albedo = material, material.rd
    if not isinstance(albedo, Albedo):
        return m.ra, m.rd
    faces = scene.mesh.faces
    if points == "pixels":
        rd = evaluate(albedo, faces, face, bary)
    elif points == "vertices" and albedo.kind == "vertices":
        rd = albedo.values.T
    elif points == "faces" and albedo.kind != "texture":
        n = faces.shape[0]
        rd = evaluate(albedo, faces, jnp.arange(n, dtype=jnp.int32), jnp.full((3, n), 1 / 3, albedo.values.dtype))
    else:
        return None
    return (m.ra[:, None] * rd if albedo.ambient else m.ra), rd


def _light(terms: tuple, scene: Scene, material: Material, at: tuple | None) -> Float[Array, "C N"]:
    """At the points of `terms` (`_point_terms`): the colour `(3, N)` from the material there (`at`, from
    `_material_at`), or where that is `None` the light `(D, S)` stacked `(6, N)`, for `_modulate`."""
    n_dot_l, base, weight = terms
    diffuse, specular = light_terms(n_dot_l, base, scene.lights.intensity, material.h, weight)
    if at is None:
        return jnp.concatenate([diffuse, specular])
    return combine(scene.ambient[:, None], diffuse, specular, *at, material.rs)


def _modulate(light: Float[Array, "6 P"], scene: Scene, material: Material, face, bary) -> Float[Array, "3 P"]:
    """The colour at pixels from the light `(D, S)` brought to them (`_light`) and the albedo map there."""
    ra, rd = _material_at(material, scene, "pixels", face, bary)
    return combine(scene.ambient[:, None], light[:3], light[3:], ra, rd, material.rs)


def _corners(attr: Float[Array, "C V"], faces: Int[Array, "F 3"]) -> tuple[Float[Array, "C F"], ...]:
    return tuple(jnp.take(attr, faces[:, k], axis=1, mode="clip") for k in range(3))


def _shade_faces(face_id: Int[Array, "H W"], scene: Scene, material: Material, opts: RenderOptions,
                 backend: str = "auto") -> Float[Array, "H W 3"]:
    """`shade(rasterize(scene), ...)` from the face ids alone, for `render`.

    Gouraud colours and Phong positions and normals are interpolated by `face_interpolant`'s
    per-face functions of the pixel centre: the same values as through the fragments'
    barycentrics, up to rounding, at a fraction of the gathers.
    """
    m = _checked(material, scene)
    lights, camera, mesh, faces = scene.lights, scene.camera, scene.mesh, scene.mesh.faces
    mapped = isinstance(m.rd, Albedo)

    def interpolate(corners):
        interpolant = face_interpolant(camera, mesh, corners, opts.interpolation == "perspective")
        return interpolate_faces(camera, face_id, interpolant)

    def with_bary(corners):  # the pixels' barycentrics too: a one-hot attribute per corner
        one_hot = jnp.eye(3, dtype=corners[0].dtype)[:, :, None]
        return tuple(jnp.concatenate([c, jnp.broadcast_to(one_hot[k], (3, c.shape[1]))]) for k, c in enumerate(corners))

    face, bary = jnp.maximum(face_id, 0).reshape(-1), None
    if opts.shading == "flat":
        at = _material_at(m, scene, "faces")
        lit = jnp.take(_light(face_geometry(scene, opts, backend), scene, m, at), face, axis=1, mode="clip")
        if at is None:
            bary = jnp.stack(interpolate(with_bary(_corners(jnp.zeros((0, faces.shape[0]), lit.dtype), faces)))[0])
    elif opts.shading == "gouraud":
        at = _material_at(m, scene, "vertices")
        corners = _corners(_light(vertex_geometry(scene, opts, backend=backend), scene, m, at), faces)
        if opts.two_sided:
            front = front_facing(scene)[None]
            back = _corners(_light(vertex_geometry(scene, opts, flip=True, backend=backend), scene, m, at), faces)
            corners = tuple(jnp.where(front, c, b) for c, b in zip(corners, back))
        rows = corners[0].shape[0]
        values = jnp.stack(interpolate(with_bary(corners) if at is None else corners)[0])
        lit, bary = values[:rows], values[rows:]
    else:
        # The perspective-correct position is where the pixel's ray meets the face, at the
        # fragment's depth w = 1 / den: eye + w D, with no per-face data beyond den.
        on_ray = opts.interpolation == "perspective" and camera.projection == "perspective"
        attr = mesh.vertex_normals.T if on_ray else jnp.concatenate([mesh.vertices, mesh.vertex_normals], axis=-1).T
        corners = _corners(attr, faces)
        if opts.two_sided:
            # unit(-n) is -unit(n) exactly: flipping the corners is flipping the pixel normal.
            front = front_facing(scene)[None]
            corners = tuple(jnp.concatenate([c[:-3], jnp.where(front, c[-3:], -c[-3:])]) for c in corners)
        rows = corners[0].shape[0]
        values, q = interpolate(with_bary(corners) if opts.shadows or mapped else corners)
        values = jnp.stack(values)
        if on_ray:
            normal, ray = values[:rows], pixel_rays(camera, q.dtype)
            position, view = camera.eye[:, None] + ray / q[None], unit(-ray)
        else:
            position, normal = values[:3], values[3:rows]
            view = view_points(camera, position)
        shadow = None
        if opts.shadows:
            flip = ~front_facing(scene)[face] if opts.two_sided else None
            shadow = _point_shadow(scene, face, values[rows:], flip, (face_id >= 0).reshape(-1), backend)
        at = _material_at(m, scene, "pixels", face, values[rows:] if mapped else None)
        lit = _light(_point_terms(position, unit(normal), view, lights, opts.specular, shadow), scene, m, at)
    image = lit if at is not None else _modulate(lit, scene, m, face, bary)
    image = jnp.where((face_id >= 0).reshape(1, -1), image, 0)
    return image.T.reshape(face_id.shape + (3,))


@bounded  # a call that ends with more than the budget of programs compiled releases them
@eqx.filter_jit
def render(
    scene: Scene,
    material: Material,
    options: RenderOptions | str | None = None,
    specular: Literal["phong", "blinn"] | None = None,
    interpolation: Literal["perspective", "screen"] | None = None,
    two_sided: bool | None = None,
    cull_backfaces: bool = False,
    *,
    shading: Literal["flat", "gouraud", "phong"] | None = None,
    shadows: bool | None = None,
    backend: Literal["auto", "compiled", "jax"] = "auto",
    samples: int = 1,
) -> Float[Array, "H W 3"]:
    """`shade(rasterize(scene), scene, material, options)`: an `(H, W, 3)` linear image.

    The same image up to rounding, computed from the face ids without the fragments:
    per-face interpolation formulas (`_raster.face_interpolant`) replace the barycentrics.

    `options` and the shading keywords are as in `shade` (the older positional order
    `render(scene, material, shading, specular, interpolation, two_sided, cull_backfaces)`
    still works); `cull_backfaces` and `backend` (`"auto"`, `"compiled"` or `"jax"`) are passed
    to `rasterize` (and, with `shadows=True`, to the visibility test: `shade`). Differentiable with
    respect to the material, the lights, and (inside faces) vertex positions and the camera; cast
    shadows are a hard 0/1 with no derivative, so a moving shadow edge is not in the gradient. Jit-compiled (`equinox.filter_jit`: the options are
    static); calls with same-shaped scenes reuse one compilation.

    `samples=k` (static) antialiases: each pixel is the mean of a `k x k` grid of point samples
    evenly spread over its footprint (at `(j + (b + 0.5) / k, i + (a + 0.5) / k)`), i.e. the
    image rendered at `k` times the width and height, box-filtered; the background counts as 0.
    """
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise OptionError(f"samples must be a positive integer (k for k x k samples a pixel), got {samples!r}")
    opts = resolve_options(options, shading=shading, specular=specular, interpolation=interpolation, two_sided=two_sided,
                           shadows=shadows)

    def draw(s: Scene):
        face_id = _face_id(s, backend, None, cull_backfaces)
        return _shade_faces(face_id, s, material, opts, backend)

    if samples == 1:
        return draw(scene)
    k, cam = int(samples), scene.camera
    fine = Camera(cam.eye, cam.target, cam.up, cam.fov_y, cam.width * k, cam.height * k, cam.projection,
                  cam.ortho_height, cam.near)
    image = draw(Scene(scene.mesh, fine, scene.lights, scene.ambient))
    return image.reshape(cam.height, k, cam.width, k, image.shape[-1]).mean(axis=(1, 3))
