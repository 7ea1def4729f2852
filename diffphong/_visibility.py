"""Cast shadows: whether each light reaches each shaded point, from the scene's own triangles.

The rule (one for the compiled kernel, `_visibility.cc`, and the pure-JAX path here):

- A shaded point is lit by light i when the segment from its **shadow-ray origin** `o` to the
  light meets no triangle of the mesh, other than the point's own face, at a parameter
  `t in (t_min, 1)` of `o + t (light - o)`, with `t_min = offset / |light - o|` and `offset =
  SHADOW_OFFSET` times the diagonal of the mesh's bounding box: a hit that close to the origin
  is the surface itself. A triangle at or behind the light does not count.
- **Origins.** Smooth (interpolated) normals put the shading terminator on the wrong side of a
  coarse mesh's faces: a point whose shading normal faces the light may lie on a face that
  does not, and a plain segment test then shadows it (0.5-1.4% of a convex icosphere's covered
  pixels). So the origin is moved off the flat face towards the smooth surface the normals
  describe (Hanika, "Hacking the shadow terminator", Ray Tracing Gems II, 2021): for a point
  `p` of face `(v_0, v_1, v_2)` with vertex normals `n_k` and barycentrics `b_k`,

      o = p + sum_k b_k max(0, (v_k - p).n_k) n_k,

  i.e. `p` is lifted to each vertex's tangent plane where it lies below it, and the lifts are
  blended. At a vertex (`b_k = 1`) and on a flat patch, `o = p`.
  - Phong shading: at each pixel's point, with the interpolated barycentrics; its face skipped.
  - Gouraud shading: at each vertex (the seed computes Gouraud intensities at the vertices),
    `o = v`; the faces around it meet the segment only at `t = 0`, below `t_min`.
  - Flat shading: at each face's centroid, whose normal is the face's own: `o` = the centroid,
    its face skipped.
  On a convex mesh no segment from such an origin towards a light its normal faces meets
  another face, so a convex mesh casts no shadow on itself (tested on the bundled meshes).
- Only rays that matter are cast (`active`: the light faces the shading normal, on covered
  points); the others read 0, where the model's terms are 0 anyway.

Visibility is a hard 0/1: it has no derivative. Gradients of a shadowed image are exact with
respect to the material, the light intensities and the falloff; with respect to light and
vertex positions they hold inside lit and shadowed regions and miss the moving shadow edge.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _compiled
from ._errors import OptionError

SHADOW_OFFSET = 1e-5  # of the mesh's bounding-box diagonal: hits nearer the origin are the surface itself
BACKENDS = ("auto", "compiled", "jax")
VISIBILITY_TARGET = "diffphong_visibility"
_CHUNK_TESTS = 1 << 22  # ray-triangle pairs per step of the pure-JAX path


def shadow_offset(vertices: Float[Array, "V 3"]) -> Float[Array, ""]:
    """`SHADOW_OFFSET` times the diagonal of the vertices' bounding box (no gradient)."""
    v = jax.lax.stop_gradient(vertices)
    extent = jnp.max(v, axis=0) - jnp.min(v, axis=0)
    return SHADOW_OFFSET * jnp.sqrt(jnp.sum(extent * extent))


def lifted(position: Float[Array, "3 P"], corners: tuple, normals: tuple, bary: Float[Array, "3 P"]) -> Float[Array, "3 P"]:
    """The shadow-ray origin of points `position` on faces with corner positions and unit vertex normals
    `corners`, `normals` (three `(3, P)` each) at barycentrics `bary`: the module's lifting rule."""
    out = position
    for k in range(3):
        n, v = normals[k], corners[k]
        below = (v[0] - position[0]) * n[0] + (v[1] - position[1]) * n[1] + (v[2] - position[2]) * n[2]
        out = out + (bary[k] * jnp.maximum(below, 0))[None] * n
    return out


def _hits(o, d, t_min, a, e1, e2):
    """Moller-Trumbore for rays `o + t d` (`(3, C, 1)`, `t_min` `(C, 1)`) against faces `(3, 1, F)`:
    `(C, F)` bool, written operation for operation as `_visibility.cc`'s `hits`."""
    p = (d[1] * e2[2] - d[2] * e2[1], d[2] * e2[0] - d[0] * e2[2], d[0] * e2[1] - d[1] * e2[0])
    det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2]
    s = (o[0] - a[0], o[1] - a[1], o[2] - a[2])
    q = (s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0])
    safe = jnp.where(det == 0, 1, det)
    u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) / safe
    v = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) / safe
    t = (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) / safe
    return (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > t_min) & (t < 1)


def _visible_jax(origin, light, vertices, faces, skip, active, offset) -> Bool[Array, "M P"]:
    """The pure-JAX path: every ray against every face, in chunks of rays (exact, O(P F) work)."""
    num_faces = faces.shape[0]
    a, b, c = (jnp.take(vertices, faces[:, k], axis=0).T[:, None, :] for k in range(3))  # (3, 1, F)
    e1, e2 = b - a, c - a
    face_ids = jnp.arange(num_faces, dtype=jnp.int32)[None, :]
    chunk = int(max(1, min(origin.shape[0], _CHUNK_TESTS // max(num_faces, 1))))
    pad = (-origin.shape[0]) % chunk
    o_all = jnp.pad(origin, ((0, pad), (0, 0)))
    skip_all = jnp.pad(skip, (0, pad), constant_values=-1)

    def one_light(l):
        def step(args):
            o, sk = args
            o = o.T[:, :, None]  # (3, C, 1)
            d = l[:, None, None] - o
            t_min = offset / jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            hit = _hits(o, d, t_min, a, e1, e2) & (face_ids != sk[:, None])
            return jnp.any(hit, axis=1)

        pieces = (o_all.reshape(-1, chunk, 3), skip_all.reshape(-1, chunk))
        return jax.lax.map(step, pieces).reshape(-1)[: origin.shape[0]]

    blocked = jnp.stack([one_light(light[m]) for m in range(light.shape[0])]) if num_faces else \
        jnp.zeros(active.shape, bool)
    return active & ~blocked


def _visible_compiled(origin, light, vertices, faces, skip, active, offset, normals=None, flip=None) -> Bool[Array, "M P"]:
    """The kernel; with `normals` and `flip`, `origin` holds each point's barycentrics on its face `skip`
    and the kernel lifts it (`_lifted_origins`' arithmetic) for the active rays only."""
    _register()
    call = jax.ffi.ffi_call(VISIBILITY_TARGET, jax.ShapeDtypeStruct(active.shape, jnp.uint8), vmap_method="sequential")
    lift = normals is not None
    if not lift:
        normals, flip = vertices, jnp.zeros(skip.shape, jnp.uint8)
    out = call(origin, light, vertices, normals, faces, skip, flip.astype(jnp.uint8), active.astype(jnp.uint8), offset,
               lift=lift, threads=np.int32(0))
    return out.astype(bool)


@functools.cache
def _register() -> None:
    module, _ = _compiled._load()
    if module is None or not hasattr(module, "visibility"):
        raise OptionError(_compiled.missing_message())
    jax.ffi.register_ffi_target(VISIBILITY_TARGET, module.visibility, platform="cpu")


def _compiled_ok() -> bool:
    module, _ = _compiled._load()
    return module is not None and hasattr(module, "visibility") and jax.default_backend() == "cpu"


def _lifted_origins(face, bary, flip, vertices, normals, faces) -> Float[Array, "3 P"]:
    """`lifted` at the points of faces `face` `(P,)` with barycentrics `bary` `(3, P)`, the point itself
    blended from the corners (`p = b0 v0 + b1 v1 + b2 v2`), normals negated where `flip`: as the kernel."""
    corners = [jnp.take(vertices.T, jnp.take(faces[:, k], face, mode="clip"), axis=1, mode="clip") for k in range(3)]
    normals = [jnp.take(normals.T, jnp.take(faces[:, k], face, mode="clip"), axis=1, mode="clip") for k in range(3)]
    sign = jnp.where(flip, -1, 1).astype(vertices.dtype)[None]
    position = jnp.zeros(corners[0].shape, vertices.dtype)
    for k in range(3):
        position = position + bary[k][None] * corners[k]
    return lifted(position, corners, [n * sign for n in normals], bary)


def _operands(light_position, vertices, *points):
    """The kernel's float operands in one dtype, without gradients, and the mesh's `offset`."""
    dtype = jnp.result_type(light_position, vertices, *points)
    if dtype not in _compiled.DTYPES:
        dtype = jnp.dtype(jnp.float32)
    cast = [jax.lax.stop_gradient(jnp.asarray(x, dtype)) for x in (light_position, vertices, *points)]
    return dtype, cast, shadow_offset(cast[1]).astype(dtype)


def _use_compiled(backend: str) -> bool:
    if backend not in BACKENDS:
        raise OptionError(f"unknown backend {backend!r}; valid: {', '.join(map(repr, BACKENDS))}")
    if backend == "compiled" and not _compiled_ok():
        raise OptionError(_compiled.missing_message() if not _compiled.available()
                          else "the compiled visibility kernel runs on the CPU backend only; use backend='jax'")
    return backend == "compiled" or (backend == "auto" and _compiled_ok())


def lifted_visibility(
    face: Int[Array, "P"],
    bary: Float[Array, "3 P"],
    flip: Bool[Array, "P"],
    light_position: Float[Array, "M 3"],
    vertices: Float[Array, "V 3"],
    normals: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    active: Bool[Array, "M P"],
    backend: str = "auto",
) -> Float[Array, "M P"]:
    """`visibility` from the points of faces `face` at barycentrics `bary` (Phong shading's pixels), each
    lifted off its face (`lifted`, the normals negated where `flip`: a face shaded from behind), its own
    face skipped. The compiled kernel lifts the active rays' points itself; the JAX path lifts them all."""
    dtype, (light, v, n, b), offset = _operands(light_position, vertices, normals, bary)
    f, face = jnp.asarray(faces, jnp.int32), jnp.asarray(face, jnp.int32)
    active = jnp.asarray(active, bool)
    if _use_compiled(backend):
        return _visible_compiled(b.T, light, v, f, face, active, offset, n, jnp.asarray(flip)).astype(dtype)
    origin = _lifted_origins(face, b, jnp.asarray(flip), v, n, f)
    return _visible_jax(origin.T, light, v, f, face, active, offset).astype(dtype)


def visibility(
    origin: Float[Array, "3 P"],
    light_position: Float[Array, "M 3"],
    vertices: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    skip: Int[Array, "P"],
    active: Bool[Array, "M P"],
    backend: str = "auto",
) -> Float[Array, "M P"]:
    """Whether light m reaches shadow-ray origin p (the module's rule): `(M, P)` 0/1 in the origins' dtype.

    **Arguments:** `origin` `(3, P)` (from `lifted`, or the vertices or face centroids); the
    lights; the mesh; `skip` `(P,)` the face each ray ignores (its own, -1 for none); `active`
    `(M, P)` which rays to cast (others read 0); `backend`: `"compiled"` (the C++ kernel, CPU: each ray
    against the faces of its cell of a grid over the mesh as projected from its light, or a bounding
    volume hierarchy where the mesh is not all in front of the light), `"jax"` (every ray against
    every face: exact, for GPU/TPU and installs without a compiler) or `"auto"` (the kernel where it
    is built and the backend is the CPU). Both apply the same test with the same arithmetic. The
    kernel keeps the grids of its last meshes and lights (matched on their exact bytes, 8 grids and
    64 MB at most): a call that changes only the points, e.g. another camera, builds none.
    No gradient flows through the result.
    """
    dtype, (light, v, o), offset = _operands(light_position, vertices, origin)
    f, skip = jnp.asarray(faces, jnp.int32), jnp.asarray(skip, jnp.int32)
    fn = _visible_compiled if _use_compiled(backend) else _visible_jax
    return fn(o.T, light, v, f, skip, jnp.asarray(active, bool), offset).astype(dtype)  # o.T: a ray's numbers together
