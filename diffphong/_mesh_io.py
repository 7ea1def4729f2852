"""Reading mesh files with trimesh (imported on first use: it is slow to import).

An OBJ file of nothing but `v x y z` and triangle `f a b c` lines (the bundled meshes, the
Stanford bunny) is read by `_plain_obj` with numpy alone, to the same arrays as trimesh's reader
gives: a process that only loads such a mesh never imports trimesh (half a second here).
"""

import contextlib
import hashlib
import io
import os
import pathlib
import re

import numpy as np

from ._errors import MeshError
from ._mesh import Mesh, check_faces
from ._programs import program_dir

FORMATS = (".obj", ".ply", ".stl", ".off", ".gltf", ".glb")


def trimesh_arrays(tm):
    """`(points, faces, normals or None)` of a `trimesh.Trimesh`, or of a `trimesh.Scene` concatenated."""
    import trimesh

    if isinstance(tm, trimesh.Scene):
        return _concatenate_scene(tm)
    if isinstance(tm, trimesh.Trimesh):
        return tm.vertices, tm.faces, _stored_normals(tm)
    raise MeshError(f"expected a trimesh.Trimesh or trimesh.Scene, got {type(tm).__name__}")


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
    import trimesh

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
        tri = check_faces(geometry.faces, len(vertices))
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


def _check_obj_zero_index(path: pathlib.Path, data: bytes | None) -> None:
    if data is None:
        return  # unreadable: trimesh reports it
    match = _OBJ_ZERO_INDEX.search(data)
    if match:
        line = data.count(b"\n", 0, match.start()) + 1
        raise MeshError(f"{path}: face index out of range on line {line}: OBJ indices start at 1, got 0")


_PLAIN_INDICES = re.compile(rb"[0-9 \t]*")


def _plain_obj(data: bytes):
    """`(points, faces)` of an OBJ holding only `v x y z`, triangle `f a b c` (positive indices, in
    range), comment and blank lines; else `None` (the file goes to trimesh).

    As trimesh's OBJ reader (`process=False`): vertices no face uses are dropped, the others kept
    in file order, faces as written.
    """
    # Keywords as trimesh matches them: at the start of the line, followed by a space.
    lines = [line.rstrip() for line in data.split(b"\n")]
    vertices = [line[2:] for line in lines if line[:2] == b"v "]
    faces = [line[2:] for line in lines if line[:2] == b"f "]
    other = sum(1 for line in lines if not line.strip() or line[:1] == b"#")
    if not vertices or not faces or len(vertices) + len(faces) + other != len(lines):
        return None  # other statements (vt, vn, o, g, usemtl...): trimesh's reader
    if any(len(x.split()) != 3 for x in vertices) or any(len(x.split()) != 3 for x in faces):
        return None  # colours, weights, polygons
    indices = b" ".join(faces)
    if not _PLAIN_INDICES.fullmatch(indices):
        return None  # v/vt/vn references or negative indices
    try:
        points = np.array(b" ".join(vertices).split(), dtype=np.float64).reshape(-1, 3)
    except ValueError:
        return None
    tri = np.array(indices.split(), dtype=np.int64).reshape(-1, 3) - 1
    if tri.min() < 0 or tri.max() >= len(points):
        return None  # trimesh's path reports it
    used = np.unique(tri)
    if used.size < len(points):
        index = np.full(len(points), -1, np.int64)
        index[used] = np.arange(used.size)
        points, tri = points[used], index[tri]
    return points, tri


def _cache_path(path: pathlib.Path, data: bytes, welded: bool) -> pathlib.Path | None:
    """Where the parsed arrays of this file's content are kept, or None when no cache is on.

    Keyed by the content (not the name or time), the weld choice, trimesh's version and the
    package's sources, so an edited file, another trimesh or an edited parser re-parses.
    """
    from importlib import metadata

    from ._programs import fingerprint, program_dir

    folder = program_dir()
    if folder is None:
        return None
    try:
        trimesh_version = metadata.version("trimesh")
    except metadata.PackageNotFoundError:
        trimesh_version = None
    digest = hashlib.sha256(data)
    digest.update(repr((path.suffix.lower(), welded, trimesh_version, fingerprint())).encode())
    return folder / "diffphong-meshes" / f"{digest.hexdigest()[:32]}.npz"


def _read_cached(cache: pathlib.Path | None):
    if cache is None:
        return None
    try:
        with np.load(cache, allow_pickle=False) as f:
            return f["points"], f["faces"], (f["normals"] if "normals" in f else None)
    except (OSError, ValueError, KeyError, EOFError):
        return None


def _write_cached(cache: pathlib.Path | None, points, faces, normals) -> None:
    if cache is None:
        return
    from ._programs import _write_atomic

    buffer = io.BytesIO()
    arrays = dict(points=points, faces=faces, **({} if normals is None else dict(normals=normals)))
    np.savez(buffer, **arrays)
    with contextlib.suppress(OSError):  # a read-only cache costs speed, never the result
        _write_atomic(cache, buffer.getvalue())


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

    Inside `diffphong._programs.program_cache` (the command line) the parsed arrays are kept by
    the file's content hash, so a later process skips importing trimesh (half a second); `Mesh` checks
    them as always.
    """
    path = pathlib.Path(path)
    ext = path.suffix.lower()
    if ext not in FORMATS:
        raise MeshError(
            f"{path}: unsupported mesh format {ext or '(no extension)'!r}; valid: {', '.join(FORMATS)}"
        )
    if not path.is_file():
        raise MeshError(f"{path}: no such file")
    data = None
    with contextlib.suppress(OSError):  # unreadable: trimesh reports it below
        data = path.read_bytes()
    cache = None if program_dir() is None or data is None else _cache_path(path, data, crease_angle is not None)
    cached = _read_cached(cache)
    if cached is not None:
        try:
            return Mesh(cached[0], cached[1], vertex_normals=cached[2], crease_angle=crease_angle)
        except MeshError as e:
            raise MeshError(f"{path}: {e}") from None
    plain = _plain_obj(data) if ext == ".obj" and data is not None else None
    if plain is not None:
        try:
            return _finish(*plain, None, crease_angle, cache)
        except MeshError as e:
            raise MeshError(f"{path}: {e}") from None
    import trimesh

    options = {}
    if ext == ".obj":
        _check_obj_zero_index(path, data)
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
        return _finish(*_concatenate_scene(scene), crease_angle, cache)
    except MeshError as e:
        raise MeshError(f"{path}: {e}") from None


def _finish(points, faces, normals, crease_angle, cache) -> Mesh:
    """The `Mesh` of parsed arrays (welded unless the file's normals are used), kept in `cache`."""
    if normals is None or crease_angle is not None:
        points, faces = _weld(points, faces)
        normals = None
    mesh = Mesh(points, faces, vertex_normals=normals, crease_angle=crease_angle)
    _write_cached(cache, points, faces, normals)  # only what `Mesh` accepted
    return mesh


def _file_parts(path: str | os.PathLike) -> list:
    """A mesh file's triangle parts as trimesh reads them for `load_mesh` (`_concatenate_scene`'s order):
    `(name, geometry, faces, transform)` each, the faces reversed where the transform mirrors."""
    import trimesh

    path = pathlib.Path(path)
    ext = path.suffix.lower()
    if ext not in FORMATS or not path.is_file():
        raise MeshError(f"{path}: no such file" if ext in FORMATS else
                        f"{path}: unsupported mesh format {ext or '(no extension)'!r}; valid: {', '.join(FORMATS)}")
    options = {"skip_materials": True} if ext == ".obj" else {}
    try:
        scene = trimesh.load_scene(str(path), file_type=ext[1:], process=False, **options)
    except Exception as e:
        raise MeshError(f"{path}: cannot read the {ext[1:].upper()} file ({type(e).__name__}: {e})"[:300]) from None
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geometry = scene.geometry[name]
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        faces = np.asarray(geometry.faces)
        parts.append((name, geometry, faces[:, ::-1] if np.linalg.det(transform[:3, :3]) < 0 else faces, transform))
    if not parts:
        raise MeshError(f"{path}: no faces")
    return parts


def _check_corners(path, mesh: Mesh | None, positions: np.ndarray, what: str) -> None:
    """Raise `MeshError` where the file's face corners `(F, 3, 3)` are not `mesh`'s."""
    if mesh is None:
        return
    mine = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)]
    if mine.shape != positions.shape or not np.allclose(mine, positions, rtol=1e-6, atol=1e-6 * np.ptp(mine)):
        raise MeshError(f"{path}: the file's faces are not the mesh's ({len(positions)} faces against"
                        f" {mine.shape[0]}, or other corners): its {what} do not belong to this mesh")


def _corner_positions(geometry, faces, transform) -> np.ndarray:
    return np.asarray(geometry.vertices, np.float64)[faces] @ transform[:3, :3].T + transform[:3, 3]


def load_uv(path: str | os.PathLike, mesh: Mesh | None = None) -> np.ndarray:
    """A mesh file's texture coordinates per face corner, `(F, 3, 2)` float64 (for
    `diffphong.Albedo.texture`), read with trimesh as `load_mesh` reads the file (OBJ `vt`, glTF
    `TEXCOORD_0`, ...; (0, 0) the texture's bottom-left), so that row f belongs to `load_mesh(path)`'s
    face f: a vertex on a UV seam has other coordinates in the faces on either side.

    `mesh`: the mesh the coordinates are for; its faces' corners are checked against the file's
    (the same positions in the same order), so coordinates never land on another mesh's faces.

    Raises `MeshError` naming the path where the file cannot be read or a part has no texture coordinates.
    """
    corners, positions = [], []
    for name, geometry, faces, transform in _file_parts(path):
        uv = getattr(geometry.visual, "uv", None)
        if uv is None or len(uv) != len(geometry.vertices):
            raise MeshError(f"{path}: the part {name!r} has no texture coordinates")
        corners.append(np.asarray(uv, np.float64)[faces])
        positions.append(_corner_positions(geometry, faces, transform))
    _check_corners(path, mesh, np.concatenate(positions), "texture coordinates")
    return np.concatenate(corners)


def load_parts(path: str | os.PathLike, mesh: Mesh | None = None) -> np.ndarray:
    """A mesh file's parts as a label per face, `(F,)` int (for `diffphong.Albedo.parts`): trimesh's
    parts of the file (an OBJ's `usemtl` groups, a glTF's primitives, ...) numbered in `load_mesh`'s
    face order, so that label f belongs to `load_mesh(path)`'s face f. `mesh`: checked as `load_uv` does.

    Raises `MeshError` naming the path where the file cannot be read.
    """
    labels, positions = [], []
    for i, (_, geometry, faces, transform) in enumerate(_file_parts(path)):
        labels.append(np.full(len(faces), i))
        positions.append(_corner_positions(geometry, faces, transform))
    _check_corners(path, mesh, np.concatenate(positions), "parts")
    return np.concatenate(labels)
