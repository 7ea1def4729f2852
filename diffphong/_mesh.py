"""Triangle meshes: validation, vertex normals (smooth or split at creases) and file loading."""

import math
import os
import pathlib
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from jaxtyping import Array, ArrayLike, Float, Int

from ._errors import MeshError

# The normal a vertex gets when no non-degenerate face touches it, or when the unit normals of the
# faces around it cancel: +z, chosen only to be deterministic.
FALLBACK_NORMAL = (0.0, 0.0, 1.0)

# A cross product is only known to within a few ulps of |e1| |e2|: below that the face has no
# direction, so it counts as degenerate (scale-invariant, unlike a fixed area threshold).
_DEGENERATE_ULPS = 16.0
_CANCEL_ULPS = 64.0

FORMATS = (".obj", ".ply", ".stl", ".off", ".gltf", ".glb")


def _face_normals(xp, vertices, faces):
    """The one rule for face normals, shared by the numpy (host) and JAX (traced) paths."""
    v0, v1, v2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    e1, e2 = v1 - v0, v2 - v0
    c = xp.cross(e1, e2)
    c2 = xp.sum(c * c, axis=-1)
    tol = (_DEGENERATE_ULPS * xp.finfo(c.dtype).eps) ** 2
    ok = c2 > tol * xp.sum(e1 * e1, axis=-1) * xp.sum(e2 * e2, axis=-1)
    # sqrt of a placeholder 1 keeps values and gradients finite where the face is degenerate.
    n = c / xp.sqrt(xp.where(ok, c2, 1.0))[:, None]
    return xp.where(ok[:, None], n, 0.0), ok


def _normalize_sums(xp, sums, counts):
    """Unit vectors along `sums` (of `counts` unit normals each), FALLBACK_NORMAL where ~0."""
    s2 = xp.sum(sums * sums, axis=-1)
    tol = _CANCEL_ULPS * xp.finfo(sums.dtype).eps * xp.maximum(counts, 1)
    ok = s2 > tol * tol
    n = sums / xp.sqrt(xp.where(ok, s2, 1.0))[:, None]
    fallback = xp.asarray(FALLBACK_NORMAL, dtype=sums.dtype)
    return xp.where(ok[:, None], n, fallback[None, :])


def _float_array(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(float)


def face_normals(vertices: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "F 3"]:
    """Unit normals of the faces, `normalize((v1 - v0) x (v2 - v0))`.

    Counter-clockwise faces (seen from outside) get outward normals. A degenerate (zero-area)
    face gets the zero vector; its value and gradient are never NaN. Pure JAX: jit, vmap and
    grad safe.

    **Arguments:**

    - `vertices`: vertex positions, shape `(V, 3)`.
    - `faces`: vertex indices of each triangle, shape `(F, 3)`.

    **Returns:**

    The face normals, shape `(F, 3)`, dtype of `vertices`.
    """
    return _face_normals_jit(_float_array(vertices), jnp.asarray(faces))


def vertex_normals(vertices: Float[Array, "V 3"], faces: Int[Array, "F 3"]) -> Float[Array, "V 3"]:
    """Smooth vertex normals by the seed's rule, as a differentiable JAX function.

    Each vertex gets the normalised arithmetic (unweighted) mean of the unit normals of the
    non-degenerate faces around it; a vertex with no such face, or whose face normals cancel,
    gets `FALLBACK_NORMAL` = (0, 0, 1). This is what `Mesh` computes on the host without
    `crease_angle`; use it when moving vertices under jit.

    **Arguments:**

    - `vertices`: vertex positions, shape `(V, 3)`.
    - `faces`: vertex indices of each triangle, shape `(F, 3)`.

    **Returns:**

    Unit vertex normals, shape `(V, 3)`, dtype of `vertices`.
    """
    return _vertex_normals_jit(_float_array(vertices), jnp.asarray(faces))


# Compiled once per shape: eager dispatch of these ~30 small ops costs far more than the work.
@jax.jit
def _face_normals_jit(vertices, faces):
    return _face_normals(jnp, vertices, faces)[0]


@jax.jit
def _vertex_normals_jit(vertices, faces):
    fn, ok = _face_normals(jnp, vertices, faces)
    corners = faces.reshape(-1)
    num = vertices.shape[0]
    sums = jax.ops.segment_sum(jnp.repeat(fn, 3, axis=0), corners, num_segments=num)
    counts = jax.ops.segment_sum(jnp.repeat(ok, 3).astype(vertices.dtype), corners, num_segments=num)
    return _normalize_sums(jnp, sums, counts)


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of n nodes joined by the pairs (a, b): each node's smallest member."""
    parent = np.arange(n)
    while True:
        ra, rb = parent[a], parent[b]
        lo, hi = np.minimum(ra, rb), np.maximum(ra, rb)
        if np.all(lo == hi):
            return parent
        # Roots only ever hook onto smaller roots, so parent[i] <= i and no cycle can form.
        np.minimum.at(parent, hi, lo)
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand


def _corner_clusters(faces, fn, ok, crease_angle):
    """Group the corners (face, vertex) at each vertex into fans that share a normal.

    Two faces join at vertex v when they share a manifold edge through v whose face normals differ
    by at most `crease_angle`; edges with one face or more than two faces join nothing, and neither
    does a degenerate face (it covers no pixel, so its split-off vertex is never seen).
    """
    num_faces = len(faces)
    # Corner 3f + k is vertex faces[f, k]; edge k of face f runs from corner k to corner k + 1.
    start = np.arange(3 * num_faces)
    end = 3 * (start // 3) + (start + 1) % 3
    va, vb = faces.reshape(-1)[start], faces.reshape(-1)[end]
    key = np.minimum(va, vb) * (faces.max() + 1) + np.maximum(va, vb)
    order = np.argsort(key, kind="stable")
    _, first, counts = np.unique(key[order], return_index=True, return_counts=True)
    pair = first[counts == 2]
    e1, e2 = order[pair], order[pair + 1]
    f1, f2 = e1 // 3, e2 // 3
    # The slack lets faces exactly crease_angle apart (and any pair at 180 degrees) join despite
    # rounding.
    cos = math.cos(math.radians(crease_angle)) - 1e-12
    smooth = ok[f1] & ok[f2] & (f1 != f2) & (np.sum(fn[f1] * fn[f2], axis=-1) >= cos)
    e1, e2 = e1[smooth], e2[smooth]
    # Edge e1 runs a -> b in face f1; e2 runs a -> b or b -> a in face f2. Join the corners of
    # f1 and f2 at a, and at b.
    forward = va[e2] == va[e1]
    f2_at_a = np.where(forward, e2, end[e2])
    f2_at_b = np.where(forward, end[e2], e2)
    return _components(3 * num_faces, np.concatenate([e1, end[e1]]), np.concatenate([f2_at_a, f2_at_b]))


def _smooth_normals(vertices, faces, crease_angle):
    """Host-side normals by the mean rule, splitting vertices at creases when asked."""
    fn, ok = _face_normals(np, vertices, faces)
    corners = faces.reshape(-1)
    num = len(vertices)
    if crease_angle is None:
        out_of_corner, source = corners, np.arange(num)
    else:
        root = _corner_clusters(faces, fn, ok, crease_angle)
        roots = np.unique(root)
        unused = np.setdiff1d(np.arange(num), corners)
        vert = np.concatenate([corners[roots], unused])
        tie = np.concatenate([roots, np.zeros(len(unused), dtype=roots.dtype)])
        # Clusters in vertex order, then first corner: the identity when nothing was split.
        order = np.lexsort((tie, vert))
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
        cluster = np.full(3 * len(faces), -1, dtype=np.int64)
        cluster[roots] = rank[: len(roots)]
        out_of_corner, source = cluster[root], vert[order]
        faces = out_of_corner.reshape(-1, 3)
        vertices, num = vertices[source], len(source)
    sums, counts = np.zeros((num, 3)), np.zeros(num)
    np.add.at(sums, out_of_corner, np.repeat(fn, 3, axis=0))
    np.add.at(counts, out_of_corner, np.repeat(ok, 3))
    return vertices, faces, _normalize_sums(np, sums, counts), source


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


def _check_faces(faces, num_vertices):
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
        indices = _check_faces(faces, len(points))
        crease = _check_crease(crease_angle)
        if vertex_normals is not None:
            if crease is not None:
                raise MeshError("give either vertex_normals or crease_angle, not both (ambiguous)")
            normals, source = _check_normals(vertex_normals, len(points)), np.arange(len(points))
        else:
            points, indices, normals, source = _smooth_normals(points, indices, crease)
        self.vertices = jnp.asarray(points, dtype=dtype)
        self.faces = jnp.asarray(indices, dtype=jnp.int32)
        self.vertex_normals = jnp.asarray(normals, dtype=dtype)
        self.source_vertex = jnp.asarray(source, dtype=jnp.int32)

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
        if isinstance(tm, trimesh.Scene):
            points, faces, normals = _concatenate_scene(tm)
        elif isinstance(tm, trimesh.Trimesh):
            points, faces, normals = tm.vertices, tm.faces, _stored_normals(tm)
        else:
            raise MeshError(f"expected a trimesh.Trimesh or trimesh.Scene, got {type(tm).__name__}")
        if crease_angle is not None:
            normals = None
        return cls(points, faces, vertex_normals=normals, crease_angle=crease_angle)


def _stored_normals(tm):
    """Normals trimesh holds without computing them, or None."""
    if "vertex_normals" not in tm._cache:
        return None
    normals = np.asarray(tm._cache["vertex_normals"], dtype=np.float64)
    if normals.shape != tm.vertices.shape or not np.all(np.isfinite(normals)):
        return None
    if np.any(np.linalg.norm(normals, axis=1) == 0):
        return None
    return normals


def _concatenate_scene(scene):
    """Every triangle geometry of a scene at its instance position, as one (V, F, normals or None).

    Unlike `Scene.to_mesh`, this keeps normals read from the file and never copies visuals.
    Normals are kept only if every part has them.
    """
    points, faces, normals, offset = [], [], [], 0
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geometry = scene.geometry[name]
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        linear, shift = transform[:3, :3], transform[:3, 3]
        vertices = np.asarray(geometry.vertices)
        # Transform only when needed: 0 * inf = NaN would misreport a file's infinite coordinate.
        identity = np.array_equal(transform, np.eye(4))
        points.append(vertices if identity else vertices @ linear.T + shift[None, :])
        # Checked per part: an index past this part's vertices would silently pick the next part's.
        tri = _check_faces(geometry.faces, len(vertices))
        # A mirroring transform turns counter-clockwise faces clockwise.
        faces.append((tri[:, ::-1] if np.linalg.det(linear) < 0 else tri) + offset)
        stored = _stored_normals(geometry)
        if stored is not None:
            stored = stored @ np.linalg.inv(linear)
            stored = stored / np.linalg.norm(stored, axis=1, keepdims=True)
        normals.append(stored)
        offset += len(geometry.vertices)
    if not faces:
        raise MeshError("no faces: the scene holds no triangle mesh")
    keep = all(n is not None for n in normals)
    return np.concatenate(points), np.concatenate(faces), np.concatenate(normals) if keep else None


def _weld(points, faces):
    """Merge vertices at bitwise-equal positions, keeping the order of first occurrence."""
    _, first, inverse = np.unique(points, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    return points[first[order]], rank[inverse.reshape(-1)][faces]


# A face reference (v, v/vt, v//vn or v/vt/vn) that is 0: OBJ counts from 1 (or back from -1), and
# trimesh would silently read 0 as the last vertex.
_OBJ_ZERO_INDEX = re.compile(rb"(?m)^[ \t]*f[ \t][^\n#]*?(?<=[ \t/])[+-]?0+(?=[/ \t\r\n#]|$)")


def _check_obj_zero_index(path: pathlib.Path) -> None:
    try:
        data = path.read_bytes()
    except OSError:
        return  # trimesh reports it
    match = _OBJ_ZERO_INDEX.search(data)
    if match:
        line = data.count(b"\n", 0, match.start()) + 1
        raise MeshError(f"{path}: face index out of range on line {line}: OBJ indices start at 1, got 0")


def load_mesh(path: str | os.PathLike, crease_angle: float | None = None) -> Mesh:
    """Read a mesh file with trimesh: OBJ, PLY, STL, OFF, glTF or GLB.

    A scene of several geometries is concatenated (instance transforms applied). Normals stored in
    the file are used when every part has them and `crease_angle` is not given. Otherwise the
    vertices are first welded (merged where positions are bitwise equal: STL stores a triangle
    soup, and OBJ texture coordinates split vertices at UV seams) and normals are computed as in
    `Mesh`; pass `crease_angle` to keep sharp edges sharp.

    **Arguments:**

    - `path`: the file; its extension picks the format.
    - `crease_angle`: optional angle in degrees, as in `Mesh`.

    **Returns:**

    A `Mesh` with float64 vertices (float32 without x64).

    Raises `MeshError` naming the path for a missing, unreadable or unsupported file, or one with
    no faces or invalid data.
    """
    path = pathlib.Path(path)
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise MeshError(
            f"{path}: unsupported mesh format {ext or '(no extension)'!r}; valid: {', '.join(FORMATS)}"
        )
    if not path.is_file():
        raise MeshError(f"{path}: no such file")
    options = {}
    if ext == ".obj":
        _check_obj_zero_index(path)
        options = {"skip_materials": True}
    try:
        scene = trimesh.load_scene(str(path), file_type=ext[1:], process=False, **options)
    except Exception as e:
        why = f"{type(e).__name__}: {e}"[:200]
        if ext == ".obj" and isinstance(e, IndexError):
            raise MeshError(f"{path}: face index out of range in the OBJ file ({why})") from None
        raise MeshError(f"{path}: cannot read the {ext[1:].upper()} file ({why})") from None
    try:
        if not any(isinstance(g, trimesh.Trimesh) and len(g.faces) for g in scene.geometry.values()):
            raise MeshError(
                f"no faces: found no triangles (the file is empty, truncated or not valid {ext[1:].upper()})"
            )
        points, faces, normals = _concatenate_scene(scene)
        if normals is None or crease_angle is not None:
            points, faces = _weld(points, faces)
            normals = None
        return Mesh(points, faces, vertex_normals=normals, crease_angle=crease_angle)
    except MeshError as e:
        raise MeshError(f"{path}: {e}") from None
