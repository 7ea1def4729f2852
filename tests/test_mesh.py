import pathlib

import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest
import trimesh

from diffphong._errors import MeshError
from diffphong._mesh import FALLBACK_NORMAL, Mesh, face_normals, vertex_normals
from diffphong._mesh_io import load_mesh

DATA = pathlib.Path(__file__).resolve().parents[1] / "data" / "meshes"

# Two triangles folded at 90 degrees along the x axis, of different areas so that an area-weighted
# mean would differ from the seed's unweighted one.
FOLD_V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, -5]])
FOLD_F = np.array([[0, 1, 2], [1, 0, 3]])


def angle_deg(a, b):
    a, b = np.asarray(a), np.asarray(b)
    cos = np.sum(a * b, axis=-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def assert_unit(normals):
    normals = np.asarray(normals)
    assert np.all(np.isfinite(normals))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-12)


def test_folded_pair_mean_normals():
    m = Mesh(FOLD_V, FOLD_F)
    shared = np.array([0, -1, 1]) / np.sqrt(2)
    np.testing.assert_allclose(m.vertex_normals, [shared, shared, [0, 0, 1], [0, -1, 0]], atol=1e-15)
    np.testing.assert_array_equal(m.source_vertex, np.arange(4))
    assert m.num_vertices == 4 and m.num_faces == 2
    assert m.faces.dtype == jnp.int32 and m.source_vertex.dtype == jnp.int32


def test_folded_pair_crease():
    split = Mesh(FOLD_V, FOLD_F, crease_angle=45)
    assert split.num_vertices == 6
    np.testing.assert_array_equal(split.source_vertex, [0, 0, 1, 1, 2, 3])
    np.testing.assert_allclose(split.vertices, FOLD_V[np.asarray(split.source_vertex)])
    fn = np.asarray(face_normals(split.vertices, split.faces))
    np.testing.assert_allclose(
        np.asarray(split.vertex_normals)[np.asarray(split.faces)], fn[:, None, :].repeat(3, 1), atol=1e-15
    )
    # Exactly crease_angle apart still counts as smooth.
    joined = Mesh(FOLD_V, FOLD_F, crease_angle=90)
    np.testing.assert_allclose(joined.vertex_normals, Mesh(FOLD_V, FOLD_F).vertex_normals)


def test_degenerate_faces_no_nan():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 5, 5], [7, 7, 7]])
    f = np.array([[0, 1, 2], [0, 1, 3], [2, 2, 1], [4, 4, 4], [5, 5, 5]])
    for crease in (None, 30):
        m = Mesh(v, f, crease_angle=crease)
        assert_unit(m.vertex_normals)
    m = Mesh(v, f)
    np.testing.assert_allclose(m.vertex_normals[:3], [[0, 0, 1]] * 3)
    # Vertex 3 touches only the collinear face, 4 and 5 only point faces.
    np.testing.assert_allclose(m.vertex_normals[3:], [FALLBACK_NORMAL] * 3)
    fn = face_normals(v, f)
    np.testing.assert_allclose(fn, [[0, 0, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(vertex_normals(v, f), m.vertex_normals, atol=1e-15)
    grads = jax.jit(jax.grad(lambda x: jnp.sum(face_normals(x, f) ** 2) + jnp.sum(vertex_normals(x, f))))(v)
    assert np.all(np.isfinite(grads))


def test_cancelling_and_unused_vertices_fall_back():
    # Two copies of a triangle wound oppositely: the normals at every vertex cancel exactly.
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 3, 3]])
    m = Mesh(v, [[0, 1, 2], [0, 2, 1]])
    np.testing.assert_allclose(m.vertex_normals, [FALLBACK_NORMAL] * 4)
    np.testing.assert_allclose(vertex_normals(v, jnp.array([[0, 1, 2], [0, 2, 1]])), m.vertex_normals)
    creased = Mesh(v, [[0, 1, 2]], crease_angle=30)
    np.testing.assert_array_equal(creased.source_vertex, np.arange(4))
    np.testing.assert_allclose(creased.vertex_normals[3], FALLBACK_NORMAL)


def test_sphere_normals_radial():
    m = load_mesh(DATA / "sphere.obj")
    assert m.num_faces == 1280
    assert_unit(m.vertex_normals)
    assert angle_deg(m.vertex_normals, m.vertices).max() < 0.5
    # Neighbouring faces of icosphere-3 are ~12 degrees apart: nothing splits.
    creased = load_mesh(DATA / "sphere.obj", crease_angle=30)
    np.testing.assert_array_equal(creased.source_vertex, np.arange(m.num_vertices))
    np.testing.assert_allclose(creased.vertex_normals, m.vertex_normals)


def reference_crease(vertices, faces, crease_angle):
    """Slow, obvious crease splitting: per vertex, union-find over its faces; (corner groups, normals)."""
    fn = np.asarray(face_normals(vertices, faces))
    usable = np.any(fn != 0, axis=1)
    edge_faces, vertex_faces = {}, {}
    for f, tri in enumerate(faces.tolist()):
        for k in range(3):
            edge_faces.setdefault(frozenset((tri[k], tri[(k + 1) % 3])), []).append(f)
            vertex_faces.setdefault(tri[k], []).append(f)
    groups = {}
    for v, around in vertex_faces.items():
        parent = {f: f for f in around}

        def find(f, parent=parent):
            while parent[f] != f:
                f = parent[f]
            return f

        for f in around:
            for w in faces[f].tolist():
                shared = edge_faces.get(frozenset((v, w)), [])
                if w == v or len(shared) != 2:
                    continue
                g, h = shared
                angle = angle_deg(fn[g], fn[h]) if usable[g] and usable[h] else 999
                if angle <= crease_angle + 1e-6:
                    parent[find(g)] = find(h)
        for f in around:
            groups.setdefault((v, find(f)), set()).add(f)
    result = {}
    for (v, _), fs in groups.items():
        total = sum(fn[f] for f in fs)
        result[(v, frozenset(fs))] = total / np.linalg.norm(total)
    return result


@pytest.mark.parametrize("crease", [10, 25, 180])
def test_crease_matches_reference(crease):
    # A bumpy sphere has creases of every angle, so the split is irregular.
    base = load_mesh(DATA / "sphere.obj")
    rng = np.random.default_rng(1)
    v = np.asarray(base.vertices) * rng.uniform(0.9, 1.1, (base.num_vertices, 1))
    f = np.asarray(base.faces)[:400]
    m = Mesh(v, f, crease_angle=crease)
    faces, source, normals = np.asarray(m.faces), np.asarray(m.source_vertex), np.asarray(m.vertex_normals)
    assert (m.num_vertices > base.num_vertices) == (crease < 180)
    got = {}
    for out in range(m.num_vertices):
        fs = frozenset(np.flatnonzero(np.any(faces == out, axis=1)).tolist())
        if fs:
            got[(int(source[out]), fs)] = normals[out]
    want = reference_crease(v, f, crease)
    assert got.keys() == want.keys()
    for key, normal in want.items():
        np.testing.assert_allclose(got[key], normal, atol=1e-12)
    np.testing.assert_array_equal(faces.shape, f.shape)
    np.testing.assert_array_equal(source[faces], f)


def _per_corner(mesh):
    faces = np.asarray(mesh.faces)
    return (
        np.asarray(face_normals(mesh.vertices, mesh.faces)),
        np.asarray(mesh.vertex_normals)[faces],
        np.asarray(mesh.vertices)[faces],
    )


def test_cylinder_crease():
    plain = load_mesh(DATA / "cylinder.obj")
    m = load_mesh(DATA / "cylinder.obj", crease_angle=30)
    assert m.num_vertices == plain.num_vertices + 64
    np.testing.assert_array_equal(m.vertices, plain.vertices[m.source_vertex])
    fn, corner_n, _ = _per_corner(m)
    side = np.abs(fn[:, 1]) < 1e-12
    assert side.sum() == 64
    np.testing.assert_allclose(corner_n[side][..., 1], 0, atol=1e-12)
    cap_n = corner_n[~side]
    np.testing.assert_allclose(np.abs(cap_n[..., 1]), 1, atol=1e-12)
    np.testing.assert_allclose(cap_n[..., 1], np.sign(fn[~side, 1])[:, None].repeat(3, 1))
    np.testing.assert_allclose(cap_n[..., [0, 2]], 0, atol=1e-12)
    # Without crease_angle the rim vertices blend side and cap.
    rim = np.abs(np.linalg.norm(np.asarray(plain.vertices)[:, [0, 2]], axis=1) - 0.5) < 1e-9
    ny = np.abs(np.asarray(plain.vertex_normals)[rim, 1])
    assert rim.sum() == 64 and np.all((ny > 0.2) & (ny < 0.8))
    np.testing.assert_array_equal(plain.source_vertex, np.arange(plain.num_vertices))


def test_cone_crease():
    m = load_mesh(DATA / "cone.obj", crease_angle=30)
    fn, corner_n, corner_v = _per_corner(m)
    base = fn[:, 1] < -0.999
    assert base.sum() == 32
    np.testing.assert_allclose(
        corner_n[base], np.broadcast_to([0.0, -1, 0], corner_n[base].shape), atol=1e-12
    )
    # Rim corners of side faces: the normal leans away from the axis by the cone's slant.
    rim = ~base[:, None] & (np.abs(corner_v[..., 1] + 0.6) < 1e-9)
    assert rim.sum() == 64
    slant = np.degrees(np.arctan2(1.2, 0.6))
    np.testing.assert_allclose(angle_deg(corner_n[rim], [0, 1, 0]), slant, atol=0.5)
    outward = np.sum(corner_n[rim][:, [0, 2]] * corner_v[rim][:, [0, 2]], axis=1)
    assert np.all(outward > 0)


def test_user_normals():
    given = np.array([[0.0, 0, 2], [0, 3, 0], [4, 0, 0], [1, 1, 1]])
    m = Mesh(FOLD_V, FOLD_F, vertex_normals=given)
    np.testing.assert_allclose(m.vertex_normals, given / np.linalg.norm(given, axis=1, keepdims=True))
    bad = {
        "shape": given[:3],
        "finite": np.where(np.eye(4, 3) > 0, np.nan, given),
        "zero": np.array([[0.0, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 1]]),
    }
    for word, normals in bad.items():
        with pytest.raises(MeshError, match=word):
            Mesh(FOLD_V, FOLD_F, vertex_normals=normals)
    with pytest.raises(MeshError, match="crease_angle"):
        Mesh(FOLD_V, FOLD_F, vertex_normals=given, crease_angle=30)


@pytest.mark.parametrize(
    "vertices, faces, word",
    [
        (FOLD_V[:, :2], FOLD_F, "vertices must have shape"),
        (FOLD_V[None], FOLD_F, "vertices must have shape"),
        (FOLD_V, FOLD_F[:, :2], "faces must have shape"),
        (FOLD_V, FOLD_F + 0.5, "integer"),
        (FOLD_V, FOLD_F.astype(bool), "faces must hold real"),
        (FOLD_V, np.zeros((0, 3), int), "no faces"),
        (FOLD_V, [], "no faces"),
        (FOLD_V, [[0, 1, 2], [0, -1, 3]], "face 1 .* negative index -1"),
        (FOLD_V, [[0, 1, 2], [0, 1, 4]], "out of range: face 1 .* too large index 4"),
        (np.where(np.eye(4, 3) > 0, np.nan, FOLD_V), FOLD_F, "finite"),
        (np.where(np.eye(4, 3) > 0, np.inf, FOLD_V), FOLD_F, "finite"),
        ([["a", "b", "c"]] * 4, FOLD_F, "real numbers"),
        ([[0, 0, 0], [1, 0]], FOLD_F, "vertices"),
    ],
)
def test_bad_input(vertices, faces, word):
    with pytest.raises(MeshError, match=word):
        Mesh(vertices, faces)


@pytest.mark.parametrize("angle", [0, -5, 180.5, float("nan"), "30", True])
def test_bad_crease_angle(angle):
    with pytest.raises(MeshError, match="crease_angle"):
        Mesh(FOLD_V, FOLD_F, crease_angle=angle)


def test_dtypes():
    for dtype in (np.float32, np.float64):
        m = Mesh(FOLD_V.astype(dtype), FOLD_F, crease_angle=45)
        assert m.vertices.dtype == dtype and m.vertex_normals.dtype == dtype
        assert face_normals(m.vertices, m.faces).dtype == dtype
        assert vertex_normals(m.vertices, m.faces).dtype == dtype
        assert m.normalized().vertices.dtype == dtype
    m = Mesh(FOLD_V.astype(int).tolist(), FOLD_F.tolist())
    assert m.vertices.dtype == jnp.asarray(0.0).dtype == m.vertex_normals.dtype
    np.testing.assert_allclose(vertex_normals(m.vertices, m.faces), m.vertex_normals, atol=1e-12)


def test_normalized_and_pytree():
    m = Mesh(FOLD_V * 3 + 7, FOLD_F).normalized()
    v = np.asarray(m.vertices)
    np.testing.assert_allclose((v.min(0) + v.max(0)) / 2, 0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1).max(), 1)
    np.testing.assert_allclose(m.vertex_normals, Mesh(FOLD_V, FOLD_F).vertex_normals)
    leaves, treedef = jax.tree_util.tree_flatten(m)
    assert len(leaves) == 4
    again = jax.jit(lambda mesh: mesh.normalized())(m)
    np.testing.assert_allclose(again.vertices, m.vertices)
    point = Mesh(np.ones((3, 3)), [[0, 1, 2]]).normalized()
    np.testing.assert_allclose(point.vertices, 0)


def test_jit_vmap_and_grads():
    m = load_mesh(DATA / "torus.obj")
    fn_jit = jax.jit(face_normals)(m.vertices, m.faces)
    np.testing.assert_allclose(fn_jit, face_normals(m.vertices, m.faces))
    np.testing.assert_allclose(jax.jit(vertex_normals)(m.vertices, m.faces), m.vertex_normals, atol=1e-12)
    batch = jnp.stack([m.vertices, 2 * m.vertices])
    vn = jax.vmap(vertex_normals, in_axes=(0, None))(batch, m.faces)
    np.testing.assert_allclose(vn[1], m.vertex_normals, atol=1e-12)
    tri = jnp.array([[0.1, -0.2, 0.3], [1.2, 0.1, -0.1], [0.2, 0.9, 0.4]])
    faces = jnp.array([[0, 1, 2]])
    jax.test_util.check_grads(lambda v: face_normals(v, faces), (tri,), order=1, modes=["fwd", "rev"])
    quad = jnp.concatenate([tri, jnp.array([[1.0, 1.0, 1.2]])])
    faces2 = jnp.array([[0, 1, 2], [2, 1, 3]])
    jax.test_util.check_grads(lambda v: vertex_normals(v, faces2), (quad,), order=1, modes=["rev"])


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "off", "glb", "gltf"])
def test_load_round_trip(tmp_path, ext):
    tm = trimesh.creation.icosphere(subdivisions=1)
    path = tmp_path / f"ico.{ext}"
    tm.export(path)
    m = load_mesh(path)
    ref = Mesh(tm.vertices, tm.faces)
    # STL is a triangle soup; welding must give the shared vertices back.
    assert (m.num_vertices, m.num_faces) == (42, 80)
    np.testing.assert_allclose(np.asarray(m.vertices)[np.asarray(m.faces)], tm.vertices[tm.faces], atol=1e-7)
    np.testing.assert_allclose(
        np.asarray(m.vertex_normals)[np.asarray(m.faces)], np.asarray(ref.vertex_normals)[tm.faces], atol=1e-7
    )


OBJ_WITH_VN = """\
v 0 0 0
v 1 0 0
v 0 1 0
v 1 1 0.5
vn 0 0 2
vn 0.6 0 0.8
vn 0 -0.6 0.8
vn 1 0 0
f 1//1 2//2 3//3
f 2//2 4//4 3//3
"""


def test_obj_normals_from_file(tmp_path):
    path = tmp_path / "vn.obj"
    path.write_text(OBJ_WITH_VN)
    m = load_mesh(path)
    np.testing.assert_allclose(m.vertex_normals, [[0, 0, 1], [0.6, 0, 0.8], [0, -0.6, 0.8], [1, 0, 0]])
    # Asking for a crease angle recomputes them.
    creased = load_mesh(path, crease_angle=60)
    np.testing.assert_allclose(creased.vertex_normals[0], [0, 0, 1], atol=1e-15)
    # trimesh.load(force="mesh") copies the scene's meshes without their cache, losing the file's
    # normals; from_trimesh on the scene keeps them.
    scene = trimesh.load_scene(str(path), process=False)
    np.testing.assert_allclose(Mesh.from_trimesh(scene).vertex_normals, m.vertex_normals)
    (geometry,) = scene.geometry.values()
    np.testing.assert_allclose(Mesh.from_trimesh(geometry).vertex_normals, m.vertex_normals)
    plain = trimesh.Trimesh(geometry.vertices, geometry.faces, process=False)
    np.testing.assert_allclose(
        Mesh.from_trimesh(plain).vertex_normals, vertex_normals(plain.vertices, plain.faces)
    )
    with pytest.raises(MeshError, match="Trimesh"):
        Mesh.from_trimesh(trimesh.PointCloud(geometry.vertices))


def test_obj_without_normals_is_computed():
    text = (DATA / "cylinder.obj").read_text()
    assert "vn " not in text
    tm = trimesh.load_scene(str(DATA / "cylinder.obj"), process=False)
    (geometry,) = tm.geometry.values()
    assert "vertex_normals" not in geometry._cache


def test_scene_is_concatenated(tmp_path):
    a = trimesh.creation.icosphere(subdivisions=1)
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="a", transform=trimesh.transformations.translation_matrix([3, 0, 0]))
    scene.add_geometry(a, node_name="b", transform=np.diag([-1.0, 1, 1, 1]))
    m = Mesh.from_trimesh(scene)
    assert (m.num_vertices, m.num_faces) == (84, 160)

    def radial_error(mesh):
        v = np.asarray(mesh.vertices)
        centres = np.where(v[:, :1] > 1.5, [[3.0, 0, 0]], 0.0)
        return angle_deg(mesh.vertex_normals, v - centres).max()

    # The mirrored copy keeps outward normals only because its faces are flipped.
    assert radial_error(m) < 15
    path = tmp_path / "scene.glb"
    scene.export(path)
    loaded = load_mesh(path)
    assert loaded.num_faces == 160
    assert radial_error(loaded) < 15


def _bad_files(tmp_path):
    rng = np.random.default_rng(0)
    good = tmp_path / "good"
    good.mkdir()
    tm = trimesh.creation.icosphere(subdivisions=1)
    files = {}
    for ext in ("obj", "ply", "stl", "off", "glb"):
        (tmp_path / f"garbage.{ext}").write_bytes(rng.bytes(300))
        files[f"garbage.{ext}"] = ("cannot read", "no faces")
        tm.export(good / f"x.{ext}")
        blob = (good / f"x.{ext}").read_bytes()
        (tmp_path / f"truncated.{ext}").write_bytes(blob[: len(blob) // 3])
        files[f"truncated.{ext}"] = ("cannot read", "no faces")
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    files["points.obj"] = ("no faces",)
    (tmp_path / "index.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n")
    files["index.obj"] = ("cannot read", "index")
    (tmp_path / "nan.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    files["nan.obj"] = ("finite",)
    (tmp_path / "mesh.xyz").write_text("0 0 0\n")
    files["mesh.xyz"] = ("unsupported",)
    files["missing.obj"] = ("no such file",)
    (tmp_path / "folder.obj").mkdir()
    files["folder.obj"] = ("no such file",)
    return files


def test_bad_files_raise_mesh_error(tmp_path):
    for name, words in _bad_files(tmp_path).items():
        with pytest.raises(MeshError) as info:
            load_mesh(tmp_path / name)
        message = str(info.value)
        assert name in message, message
        assert any(word in message for word in words), message


@pytest.mark.parametrize("name", ["stanford-bunny.obj", "spot.obj", "suzanne.obj", "teapot.obj"])
def test_shared_meshes(shared_mesh, name):
    m = load_mesh(shared_mesh(name))
    assert m.num_faces > 900
    assert_unit(m.vertex_normals)
    n = m.normalized()
    v = np.asarray(n.vertices)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1).max(), 1, rtol=1e-12)
    np.testing.assert_allclose((v.min(0) + v.max(0)) / 2, 0, atol=1e-12)


def _trimesh_arrays(path):
    from diffphong._mesh_io import _concatenate_scene

    scene = trimesh.load_scene(str(path), file_type="obj", process=False, skip_materials=True)
    return _concatenate_scene(scene)[:2]


PLAIN_OBJS = {
    "unused-vertex": "v 0 0 0\nv 5 5 5\nv 1 0 0\nv 0 1 0\nf 1 3 4\n",
    "faces-out-of-order": "# two faces\nv 0 0 0\nv 1 0 0\nv 0 1 0\n\nv 1 1 0.5e-1\nf 2 4 3\nf 1\t2  3\n",
    "crlf-and-spacing": "v 0  0\t0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1  2\t3  \r\n",
}
NOT_PLAIN_OBJS = {  # read by trimesh: what the plain reader does not cover
    "quad": "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n",
    "texture": "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n",
    "negative": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n",
    "colours": "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nf 1 2 3\n",
    "object": "o tri\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
}


@pytest.mark.parametrize("name", sorted(PLAIN_OBJS) + sorted(NOT_PLAIN_OBJS))
def test_plain_obj_reader_gives_trimeshs_arrays(tmp_path, name):
    from diffphong._mesh_io import _plain_obj

    path = tmp_path / f"{name}.obj"
    path.write_text(PLAIN_OBJS.get(name) or NOT_PLAIN_OBJS[name], newline="")
    plain = _plain_obj(path.read_bytes())
    assert (plain is None) == (name in NOT_PLAIN_OBJS)
    if plain is not None:
        points, faces = _trimesh_arrays(path)
        assert np.array_equal(plain[0], points) and np.array_equal(plain[1], faces)
    # Either way load_mesh gives the mesh of trimesh's arrays.
    expected = Mesh(*_trimesh_arrays(path))
    m = load_mesh(path)
    assert np.array_equal(m.vertices, expected.vertices) and np.array_equal(m.faces, expected.faces)


@pytest.mark.parametrize("name", ["stanford-bunny.obj", "teapot.obj"])
def test_plain_obj_reader_on_shared_meshes(shared_mesh, name):
    from diffphong._mesh_io import _plain_obj

    path = shared_mesh(name)
    plain = _plain_obj(path.read_bytes())
    points, faces = _trimesh_arrays(path)
    assert plain is not None and np.array_equal(plain[0], points) and np.array_equal(plain[1], faces)


def test_loading_a_plain_obj_leaves_trimesh_unimported():
    import subprocess
    import sys

    code = ("import sys, diffphong as dp\n"
            "m = dp.load_mesh(dp.DEFAULT_SCENE.parent / 'sphere.obj')\n"
            "print(m.num_faces, 'trimesh' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True,
                         cwd=pathlib.Path(__file__).resolve().parents[1])
    assert out.stdout.split() == ["1280", "False"]
