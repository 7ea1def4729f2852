"""Face and vertex normals, and the crease splitting that keeps sharp edges sharp.

A vertex normal is the normalised mean of the unit normals of the non-degenerate faces around
the vertex; with a crease angle, a vertex is first split into one copy per fan of faces joined
across edges that turn by at most that angle (connected components by union-find).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

# The normal a vertex gets when no non-degenerate face touches it, or when the unit normals of the
# faces around it cancel: +z, chosen only to be deterministic.
FALLBACK_NORMAL = (0.0, 0.0, 1.0)

# A cross product is only known to within a few ulps of |e1| |e2|: below that the face has no
# direction, so it counts as degenerate (scale-invariant, unlike a fixed area threshold).
_DEGENERATE_ULPS = 16.0
_CANCEL_ULPS = 64.0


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


