"""The triangle mesh: vertices, faces and vertex normals, validated on the host."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._errors import MeshError
from ._normals import FALLBACK_NORMAL as FALLBACK_NORMAL, _smooth_normals
from ._normals import face_normals as face_normals, vertex_normals as vertex_normals


def _real_array(name, value):
    if isinstance(value, jax.core.Tracer):
        raise MeshError(f"Mesh checks {name} on the host, so it cannot be built under jit/vmap/grad")
    try:
        array = np.asarray(value)
    except Exception as e:
        raise MeshError(f"{name} must be an array of shape (N, 3): {e}") from None
    if array.ndim != 2 or array.shape[1] != 3:
        raise MeshError(f"{name} must have shape (N, 3), got shape {array.shape}")
    if not (np.issubdtype(array.dtype, np.integer) or jnp.issubdtype(array.dtype, jnp.floating)):
        raise MeshError(f"{name} must hold real numbers, got dtype {array.dtype}")
    return array


def _check_finite(name, array):
    bad = np.flatnonzero(~np.all(np.isfinite(array), axis=1))
    if len(bad):
        raise MeshError(
            f"{name} must be finite, but {len(bad)} of {len(array)} hold NaN or infinite values "
            f"(the first is row {bad[0]} = {array[bad[0]].tolist()})"
        )


def _check_vertices(vertices):
    array = _real_array("vertices", vertices)
    floating = jnp.issubdtype(array.dtype, jnp.floating)
    dtype = jax.dtypes.canonicalize_dtype(array.dtype if floating else float)
    array = array.astype(np.float64)
    _check_finite("vertices", array)
    return array, dtype


def check_faces(faces, num_vertices):
    if np.size(faces) == 0:
        raise MeshError("the mesh has no faces")
    array = _real_array("faces", faces)
    if not np.issubdtype(array.dtype, np.integer):
        if not np.all(np.isfinite(array) & (array == np.round(array))):
            raise MeshError("faces must hold integer vertex indices, got non-integer values")
    array = array.astype(np.int64)
    if num_vertices >= 2**31:
        raise MeshError(f"too many vertices ({num_vertices}) for int32 face indices")
    for bad, what in ((array < 0, "a negative"), (array >= num_vertices, "a too large")):
        if bad.any():
            face, k = np.argwhere(bad)[0]
            raise MeshError(
                f"face index out of range: face {face} = {array[face].tolist()} has {what} index "
                f"{array[face, k]}; with {num_vertices} vertices the valid indices are 0..{num_vertices - 1}"
            )
    return array


def _check_normals(normals, num_vertices):
    array = _real_array("vertex_normals", normals)
    if array.shape[0] != num_vertices:
        raise MeshError(f"vertex_normals must have shape ({num_vertices}, 3), got shape {array.shape}")
    array = array.astype(np.float64)
    _check_finite("vertex_normals", array)
    length = np.linalg.norm(array, axis=1)
    zero = np.flatnonzero(length == 0)
    if len(zero):
        raise MeshError(
            f"vertex_normals must be non-zero: {len(zero)} are zero-length, first at vertex {zero[0]}"
        )
    return array / length[:, None]


def _check_crease(angle):
    if angle is None:
        return None
    if isinstance(angle, bool) or not isinstance(angle, (int, float, np.integer, np.floating)):
        raise MeshError(f"crease_angle must be a number of degrees in (0, 180], got {angle!r}")
    if not 0 < angle <= 180:
        raise MeshError(f"crease_angle must be in (0, 180] degrees, got {angle}")
    return float(angle)


class Mesh(eqx.Module):
    """A triangle mesh with one unit normal per vertex.

    Faces are counter-clockwise seen from outside, so `(v1 - v0) x (v2 - v0)` points outwards.

    **Fields:**

    - `vertices`: positions, shape `(V, 3)`, floating.
    - `faces`: vertex indices, shape `(F, 3)`, int32.
    - `vertex_normals`: unit normals, shape `(V, 3)`, dtype of `vertices`.
    - `source_vertex`: index of each vertex in the input, shape `(V,)`, int32; vertices split at
      creases share a source (the identity when nothing was split).
    """

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    vertex_normals: Float[Array, "V 3"]
    source_vertex: Int[Array, " V"]

    def __init__(
        self,
        vertices: ArrayLike,
        faces: ArrayLike,
        vertex_normals: ArrayLike | None = None,
        crease_angle: float | None = None,
    ):
        """Validate a mesh on the host and compute its normals if not given.

        Without `vertex_normals`, each vertex gets the normalised arithmetic (unweighted) mean of
        the unit normals of the non-degenerate faces around it (see `vertex_normals`); with
        `crease_angle`, a vertex is first split into one copy per fan of faces whose normals turn
        by at most `crease_angle` across each shared edge, so a cylinder keeps horizontal side
        normals and vertical cap normals. A vertex with no usable face gets (0, 0, 1).

        **Arguments:**

        - `vertices`: positions, shape `(V, 3)`. A float array keeps its dtype; integers and
          lists become JAX's default float dtype.
        - `faces`: vertex indices, shape `(F, 3)`, integer-valued, `F >= 1`.
        - `vertex_normals`: optional normals, shape `(V, 3)`, used as given after normalising
          to unit length.
        - `crease_angle`: optional angle in degrees, `0 < crease_angle <= 180`; not allowed
          together with `vertex_normals`.

        Raises `MeshError` for a bad shape, a non-integer, negative or too large face index, no
        faces, NaN or infinite values, a zero normal, or a bad `crease_angle`.
        """
        points, dtype = _check_vertices(vertices)
        indices = check_faces(faces, len(points))
        crease = _check_crease(crease_angle)
        if vertex_normals is not None:
            if crease is not None:
                raise MeshError("give either vertex_normals or crease_angle, not both (ambiguous)")
            normals, source = _check_normals(vertex_normals, len(points)), np.arange(len(points))
        else:
            points, indices, normals, source = _smooth_normals(points, indices, crease)
        # Cast on the host, then device_put: jnp.asarray(host, dtype) compiles a conversion program.
        self.vertices = jax.device_put(np.asarray(points, dtype=dtype))
        self.faces = jax.device_put(np.asarray(indices, dtype=np.int32))
        self.vertex_normals = jax.device_put(np.asarray(normals, dtype=dtype))
        self.source_vertex = jax.device_put(np.asarray(source, dtype=np.int32))

    @property
    def num_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]

    def normalized(self) -> "Mesh":
        """This mesh moved and uniformly scaled into the unit sphere.

        **Returns:**

        A `Mesh` whose bounding-box centre is the origin and whose farthest vertex is at
        distance 1 (a mesh of zero extent is only moved). Faces and normals are unchanged.
        """
        centre = 0.5 * (jnp.min(self.vertices, axis=0) + jnp.max(self.vertices, axis=0))
        moved = self.vertices - centre[None, :]
        r2 = jnp.max(jnp.sum(moved * moved, axis=1))
        scaled = moved / jnp.sqrt(jnp.where(r2 > 0, r2, 1.0))
        return eqx.tree_at(lambda m: m.vertices, self, scaled.astype(self.vertices.dtype))

    @classmethod
    def from_trimesh(cls, tm, crease_angle: float | None = None) -> "Mesh":
        """A `Mesh` from a `trimesh.Trimesh` (or a `trimesh.Scene`, concatenated).

        Normals are taken from the trimesh only when it already holds them: trimesh keeps normals
        read from a file (OBJ `vn`, PLY `nx ny nz`, glTF `NORMAL`) in `tm._cache`, and only
        computes its own (angle-weighted) ones when `tm.vertex_normals` is read, which then also
        lands there. Otherwise, or when `crease_angle` is given, normals are computed as in
        `Mesh`. Vertices are used as they are (no merging).

        **Arguments:**

        - `tm`: a `trimesh.Trimesh` or `trimesh.Scene`.
        - `crease_angle`: optional angle in degrees, as in `Mesh`.

        **Returns:**

        A `Mesh` with float64 vertices (float32 without x64).
        """
        from ._mesh_io import trimesh_arrays

        points, faces, normals = trimesh_arrays(tm)
        if crease_angle is not None:
            normals = None
        return cls(points, faces, vertex_normals=normals, crease_angle=crease_angle)


