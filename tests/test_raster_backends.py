"""The compiled (C++ through jax.ffi) and pure-JAX visibility backends of `rasterize`.

Every check compares against the JAX path, the ray caster in helpers.py, or an exact
rational reference for the fill rule; never against the kernel's own output.
"""

import fractions
import shutil
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import diffphong as dp
from diffphong import _compiled, _raster
from diffphong._raster import coverage_count

from helpers import ray_cast

DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "meshes"
PROJECT_MESHES = ["sphere.obj", "torus.obj", "cylinder.obj", "cone.obj"]
SHARED_MESHES = ["stanford-bunny.obj", "spot.obj", "suzanne.obj", "teapot.obj"]
LIGHTS = dp.PointLights([[2.0, 2.0, 3.0], [-3.0, 0.7, 1.3]], [[1.0, 0.9, 0.8], [0.3, 0.4, 0.6]])

needs_kernel = pytest.mark.skipif(not _compiled.available(), reason="the compiled z-buffer is not built")


def _cast(tree, dtype):
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def _scene(mesh, eye=(0.7, 1.1, 2.6), width=72, height=64, projection="perspective", dtype=np.float64, fov_y=50.0):
    cam = dp.Camera(eye, (0.0, 0.0, 0.0), fov_y=fov_y, width=width, height=height, projection=projection)
    return dp.Scene(_cast(mesh, dtype), _cast(cam, dtype), LIGHTS, 0.1)


def _ids(scene, backend, **kw):
    return np.asarray(dp.rasterize(scene, backend=backend, **kw).face_id)


def _raw_mesh(vertices, faces):
    """A Mesh that skips validation, so that it may hold NaN, inf or degenerate faces."""
    mesh = dp.Mesh.__new__(dp.Mesh)
    v = jnp.asarray(vertices)
    for key, value in (
        ("vertices", v),
        ("faces", jnp.asarray(faces, jnp.int32)),
        ("vertex_normals", jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], v.dtype), v.shape)),
        ("source_vertex", jnp.arange(v.shape[0], dtype=jnp.int32)),
    ):
        object.__setattr__(mesh, key, value)
    return mesh


def _ray_cast(mesh, eye, width, height, fov_y=50.0):
    """helpers.ray_cast, given only the faces whose screen bounding box holds a pixel centre.

    The ray caster's memory and time grow with pixels x faces; a face whose projection (in
    float64 numpy, with a margin) contains no pixel centre cannot be hit by any ray.
    Faces reaching behind the eye are always kept.
    """
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    eye = np.asarray(eye, np.float64)
    fwd = -eye / np.linalg.norm(eye)
    right = np.cross(fwd, (0.0, 1.0, 0.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    d = v - eye
    depth = d @ fwd
    t = np.tan(np.deg2rad(fov_y) / 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        px = (d @ right / (depth * t * width / height) + 1) * width / 2
        py = (1 - d @ up / (depth * t)) * height / 2
    px, py, depth = px[f], py[f], depth[f]
    eps = 1e-6
    hit_cols = np.ceil(px.min(1) - 0.5 - eps) <= np.minimum(np.floor(px.max(1) - 0.5 + eps), width - 1)
    hit_rows = np.ceil(py.min(1) - 0.5 - eps) <= np.minimum(np.floor(py.max(1) - 0.5 + eps), height - 1)
    in_image = (px.max(1) >= 0) & (py.max(1) >= 0)
    keep = np.flatnonzero(np.any(depth <= 0, axis=1) | (hit_cols & hit_rows & in_image))
    ids, _, dist, margin = ray_cast(v, f[keep], eye, (0, 0, 0), (0, 1, 0), fov_y, width, height)
    return np.where(ids >= 0, keep[np.maximum(ids, 0)], -1), dist, margin


def _assert_agrees_with_ray_cast(ids, mesh, eye, width, height, fov_y=50.0, min_clear=100, margin=1e-7):
    faces, _, bary_margin = _ray_cast(mesh, eye, width, height, fov_y)
    clear = (bary_margin > margin) | (faces < 0)
    assert np.sum(clear & (faces >= 0)) >= min_clear
    wrong = clear & (ids != faces)
    # A background ray may graze a silhouette within rounding: allow a couple of such pixels.
    assert np.sum(wrong & (faces >= 0)) == 0
    assert np.sum(wrong) <= 2


def _rounding_decides(scene, i, j, a, b):
    """Whether faces `a` and `b` (or the background, -1) may both own pixel (i, j) within
    rounding: one of them has the pixel centre on an edge, or their depths there tie.

    XLA contracts multiply-adds into FMAs and rewrites the normalisation of the JAX path, so
    its rounding is the compiler's choice; the C++ kernel rounds every operation (no FMA).
    The two can therefore differ, by construction, only where rounding decides.
    """
    f32 = scene.mesh.vertices.dtype == np.float32
    edge_tol, depth_tol = (1e-3, 1e-5) if f32 else (1e-9, 1e-12)  # pixels; relative depth
    s64 = _cast(scene, np.float64)
    x, y, w = (np.asarray(t) for t in s64.camera.to_pixels(s64.mesh.vertices))
    faces = np.asarray(scene.mesh.faces)
    px, py = j + 0.5, i + 0.5

    def margin_and_depth(face):
        X, Y, W = x[faces[face]], y[faces[face]], w[faces[face]]
        area = (X[1] - X[0]) * (Y[2] - Y[0]) - (X[2] - X[0]) * (Y[1] - Y[0])
        n = [1, 2, 0]
        e = np.sign(area) * ((X[n] - X) * (py - Y) - (Y[n] - Y) * (px - X))
        lam = np.roll(e, -1) / np.sum(e)
        depth = 1 / np.sum(lam / W) if scene.camera.projection == "perspective" else np.sum(lam * W)
        return np.min(e / np.hypot(X[n] - X, Y[n] - Y)), depth

    if a < 0 or b < 0:
        return abs(margin_and_depth(max(a, b))[0]) <= edge_tol
    (ma, da), (mb, db) = margin_and_depth(a), margin_and_depth(b)
    return min(abs(ma), abs(mb)) <= edge_tol or abs(da - db) <= depth_tol * abs(da)


def _assert_same_up_to_rounding(scene, got, want):
    diff = np.argwhere(got != want)
    assert len(diff) <= max(2, np.sum(want >= 0) // 1000), f"{len(diff)} pixels differ"
    for i, j in diff:
        assert _rounding_decides(scene, i, j, got[i, j], want[i, j]), f"pixel {(i, j)}: {got[i, j]} vs {want[i, j]}"


def _assert_agrees_with_jax(scene, ids, cull_backfaces=False):
    _assert_same_up_to_rounding(scene, ids, _ids(scene, "jax", cull_backfaces=cull_backfaces))


def test_kernel_is_built_where_a_compiler_is():
    # CI must never run the JAX path silently where the kernel could have been built.
    compiler = shutil.which("c++") or shutil.which("g++")
    if compiler is None:
        pytest.skip("no C++ compiler on PATH")
    assert _compiled.available(), f"{compiler} is on PATH but: {_compiled.missing_message()}"


@needs_kernel
@pytest.mark.parametrize(
    "name,dtype", [(m, np.float64) for m in PROJECT_MESHES] + [("sphere.obj", np.float32), ("torus.obj", np.float32)]
)
def test_project_meshes_agree_with_jax_and_ray_cast(name, dtype):
    mesh = dp.load_mesh(DATA / name)
    eye = (0.7, 1.1, 2.6) if dtype == np.float64 else (2.0, 1.5, -1.0)
    scene = _scene(mesh, eye, dtype=dtype)
    ids = _ids(scene, "compiled")
    _assert_agrees_with_jax(scene, ids)
    _assert_agrees_with_ray_cast(ids, mesh, eye, 72, 64, min_clear=500)
    if dtype == np.float32:
        ortho = _scene(mesh, (0.3, 2.0, 1.5), projection="orthographic", dtype=dtype)
        _assert_agrees_with_jax(ortho, _ids(ortho, "compiled"))


@needs_kernel
@pytest.mark.parametrize("name", SHARED_MESHES)
def test_real_meshes_agree_with_jax_and_ray_cast(name, shared_mesh):
    mesh = dp.load_mesh(shared_mesh(name)).normalized()
    eye = (0.6, 1.0, 2.8)
    scene = _scene(mesh, eye, width=48, height=40, dtype=np.float32)
    ids = _ids(scene, "compiled")
    _assert_agrees_with_jax(scene, ids)
    _assert_agrees_with_ray_cast(ids, mesh, eye, 48, 40, min_clear=150, margin=1e-4)


@needs_kernel
@pytest.mark.parametrize("name", ["cylinder.obj", "cone.obj"])
def test_closed_meshes_have_no_holes(name):
    mesh = dp.load_mesh(DATA / name)
    eye = (0.0, 3.0, 0.01)  # looking down on the caps: many faces meet at one vertex
    scene = _scene(mesh, eye)
    ids = _ids(scene, "compiled", cull_backfaces=True)
    faces, _, _ = _ray_cast(mesh, eye, 72, 64)
    assert np.all(ids[faces >= 0] >= 0)
    assert np.sum((ids >= 0) & (faces < 0)) <= 2
    _assert_agrees_with_jax(scene, ids, cull_backfaces=True)
    # No double coverage: a pixel drawn twice shows in ids only where the later face is
    # nearer, so the kernel's fill rule is checked pixel by pixel in the test below; here
    # the JAX path's coverage count is the reference that the rule holds on this mesh.
    assert int(np.max(coverage_count(scene, cull_backfaces=True))) <= 1


def _exact_owners(pixel_xy, faces, width, height):
    """Which faces cover each pixel centre, in exact rationals with the top-left rule as stated:
    a centre on an edge belongs to the face for which that edge is a top or a left edge."""
    owners = [[[] for _ in range(width)] for _ in range(height)]
    p = [(fractions.Fraction(x), fractions.Fraction(y)) for x, y in pixel_xy]
    for f, tri in enumerate(faces):
        a = [p[k] for k in tri]
        area = (a[1][0] - a[0][0]) * (a[2][1] - a[0][1]) - (a[2][0] - a[0][0]) * (a[1][1] - a[0][1])
        if area == 0:
            continue
        o = a if area > 0 else a[::-1]  # interior on the positive side of each edge below
        for i in range(height):
            for j in range(width):
                cx, cy = fractions.Fraction(2 * j + 1, 2), fractions.Fraction(2 * i + 1, 2)
                inside = True
                for k in range(3):
                    (x0, y0), (x1, y1) = o[k], o[(k + 1) % 3]
                    e = (x1 - x0) * (cy - y0) - (y1 - y0) * (cx - x0)
                    # Rows grow downwards: dy > 0 is a left edge, dy == 0 and dx < 0 a top edge.
                    top_left = (y1 - y0) > 0 or ((y1 - y0) == 0 and (x1 - x0) < 0)
                    inside &= e > 0 or (e == 0 and top_left)
                if inside:
                    owners[i][j].append(f)
    return owners


@needs_kernel
def test_shared_edges_through_pixel_centres_follow_the_top_left_rule():
    # A fan of triangles and a grid of squares split both ways, every vertex on a pixel centre,
    # so many edges (horizontal, vertical, diagonal, slope 1/2 and 2) run through pixel centres.
    width = height = 16
    pix = [(8.5, 8.5)] + [(x + 0.5, y + 0.5) for x, y in [(14, 8), (14, 2), (8, 2), (4, 2), (2, 6), (2, 12), (6, 14), (13, 14)]]
    fan = [(0, k, k % 8 + 1) for k in range(1, 9)]
    grid0 = len(pix)
    pix += [(x + 0.5, y + 0.5) for y in range(1, 16, 3) for x in range(1, 16, 3)]
    n = 5
    grid = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = (grid0 + r * n + c + k for k in (0, 1, n, n + 1))
            grid += [(a, b, e), (a, e, d)] if (r + c) % 2 else [(a, b, d), (b, e, d)]
    # Orthographic, ortho_height = H: world (x, y) = (px - W/2, H/2 - py), exactly.
    cam = dp.Camera.orthographic((0, 0, 3), (0, 0, 0), ortho_height=float(height), width=width, height=height)
    for faces in (fan, grid):
        world = np.array([[x - width / 2, height / 2 - y, 0.0] for x, y in pix])
        scene = dp.Scene(_raw_mesh(world, faces), cam, LIGHTS, 0.0)
        owners = _exact_owners(pix, faces, width, height)
        assert max(len(o) for row in owners for o in row) == 1  # the rule itself is watertight
        expected = np.array([[o[0] if o else -1 for o in row] for row in owners])
        assert np.sum(expected >= 0) > 100
        np.testing.assert_array_equal(_ids(scene, "compiled"), expected)
        np.testing.assert_array_equal(_ids(scene, "jax"), expected)


@needs_kernel
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_triangles_reaching_behind_the_near_plane_are_culled(dtype):
    rng = np.random.default_rng(3)
    # Camera at the origin looking down -z; w = -z. Triangles straddle w = near and w = 0.
    v = rng.uniform([-2, -2, -3], [2, 2, 1], size=(90, 3))
    v[:3] = [[-1, -1, -0.5], [1, -1, -2], [0, 1, -2]]  # a vertex exactly at w = near: culled
    v[3:6] = [[-1, -1, -0.51], [1, -1, -2], [0, 1, -2]]  # just beyond the near plane: drawn
    faces = np.arange(90).reshape(30, 3)
    cam = dp.Camera((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), fov_y=70.0, width=40, height=36, near=0.5)
    scene = dp.Scene(_cast(_raw_mesh(v, faces), dtype), _cast(cam, dtype), LIGHTS, 0.0)
    ids = _ids(scene, "compiled")
    _assert_agrees_with_jax(scene, ids)
    w = -v[faces][..., 2]
    drawn = np.unique(ids[ids >= 0])
    assert np.all(w[drawn] > 0.5)
    assert 1 in drawn and 0 not in drawn and len(drawn) >= 3


@needs_kernel
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_degenerate_and_non_finite_triangles_cover_nothing(dtype):
    big = 1e30 if dtype == np.float32 else 1e200
    v = np.array(
        [
            [-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0],  # 0: an ordinary face
            [-1.0, 0.0, 0.2], [0.0, 0.0, 0.2], [1.0, 0.0, 0.2],  # 1: collinear, zero area
            [0.5, 0.5, 0.3], [0.5, 0.5, 0.3], [0.0, 0.9, 0.3],  # 2: a repeated vertex
            [np.nan, 0.0, 0.4], [1.0, 0.0, 0.4], [0.0, 1.0, 0.4],  # 3: NaN
            [np.inf, 0.0, 0.4], [1.0, 0.0, 0.4], [0.0, 1.0, 0.4],  # 4: inf
            [-big, -big, -1.0], [big, -big, -1.0], [0.0, big, -1.0],  # 5: overflows the area
            [-1e6, -1e6, -0.5], [1e6, -1e6, -0.5], [0.0, 1e6, -0.5],  # 6: huge but finite: behind 0
        ]
    )
    faces = np.arange(len(v)).reshape(-1, 3)
    cam = dp.Camera.look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), fov_y=60.0, width=30, height=20)
    scene = dp.Scene(_cast(_raw_mesh(v, faces), dtype), _cast(cam, dtype), LIGHTS, 0.0)
    ids = _ids(scene, "compiled")
    _assert_agrees_with_jax(scene, ids)
    assert set(np.unique(ids)) == {0, 6}
    assert np.sum(ids == 6) == 30 * 20 - np.sum(ids == 0)


@needs_kernel
@pytest.mark.parametrize("width,height", [(1, 1), (7, 1), (1, 9), (50, 3), (31, 45)])
def test_tiny_and_non_square_images(width, height):
    mesh = dp.load_mesh(DATA / "sphere.obj")
    eye = (0.3, 0.4, 3.2)
    scene = _scene(mesh, eye, width=width, height=height)
    ids = _ids(scene, "compiled")
    _assert_agrees_with_jax(scene, ids)
    faces, _, margin = _ray_cast(mesh, eye, width, height)
    clear = margin > 1e-7
    np.testing.assert_array_equal(ids[clear], faces[clear])


@needs_kernel
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_one_triangle_covering_the_whole_image(projection):
    v = np.array([[-50.0, -50.0, 0.0], [50.0, -50.0, 0.0], [0.0, 80.0, 0.0]])
    cam = dp.Camera((0.1, 0.2, 4.0), (0.0, 0.0, 0.0), width=64, height=48, projection=projection)
    scene = dp.Scene(dp.Mesh(v, [[0, 1, 2]]), cam, LIGHTS, 0.0)
    assert np.all(_ids(scene, "compiled") == 0)
    assert np.all(_ids(scene, "jax") == 0)


def _full_screen_faces(num_faces, size):
    v = np.array([[-50.0, -50.0, 0.0], [50.0, -50.0, 0.0], [0.0, 80.0, 0.0]])
    cam = dp.Camera((0.1, 0.2, 4.0), (0.0, 0.0, 0.0), width=size, height=size)
    return dp.Scene(dp.Mesh(v, np.zeros((num_faces, 3), np.int32) + [0, 1, 2]), cam, LIGHTS, 0.0)


def test_window_counts_pass_int32_without_wrapping():
    # 2,200 faces covering a 4096^2 image each have (4096 / 4)^2 windows of 4 x 4 pixels:
    # 2,306,867,200 in all, past 2^31. The render itself would take minutes: count directly.
    scene, chunk = _full_screen_faces(2200, 4096), 1024

    @jax.jit
    def last_chunk(scene):
        total, samples = _raster._window_samples(scene, 4, chunk, False)
        pix, _, face, inside = samples(total - chunk)
        return total, pix, face, inside

    total, pix, face, inside = (np.asarray(a) for a in last_chunk(scene))
    assert int(total) == 2200 * 1024**2
    # The last windows (indices past 2^31) are the last face's bottom rows, ending at the last pixel.
    assert np.all(inside) and np.all(face == 2199) and pix.max() == 4096**2 - 1
    assert np.array_equal(np.unique(pix // 4096), np.arange(4096 - 4, 4096))
    with jax.enable_x64(False):  # int32 counts: an error that says so, not an empty image
        with pytest.raises(RuntimeError, match="jax_enable_x64"):
            jax.block_until_ready(last_chunk(_full_screen_faces(2200, 4096)))
        assert np.all(np.asarray(coverage_count(_full_screen_faces(3, 8))) == 3)


@needs_kernel
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_faces_cut_by_the_image_edges_and_bands(dtype, projection):
    # The kernel draws 16-row bands in blocks of up to 8 pixels, moved back inside the image
    # at its right and bottom edges: a sphere hanging over both, on a size that is a multiple
    # of neither, with faces from one to tens of pixels wide.
    mesh = dp.load_mesh(DATA / "sphere.obj")
    for width, height, fov_y in ((37, 29, 50.0), (61, 35, 15.0)):
        cam = dp.Camera((0.7, 1.1, 2.6), (-0.6, 0.6, 0.0), fov_y=fov_y, ortho_height=2.0 * fov_y / 50.0,
                        width=width, height=height, projection=projection)
        scene = dp.Scene(_cast(mesh, dtype), _cast(cam, dtype), LIGHTS, 0.1)
        ids = _ids(scene, "compiled")
        assert max(ids[:, -1].max(), ids[-1].max()) >= 0 and ids[0, 0] == -1
        _assert_agrees_with_jax(scene, ids)


@needs_kernel
def test_result_does_not_depend_on_the_thread_count():
    mesh = dp.load_mesh(DATA / "torus.obj")
    scene = _scene(mesh, width=96, height=80)
    cam = scene.camera
    x, y, w = cam.to_pixels(scene.mesh.vertices)
    results = []
    for threads in (1, 2, 3, 16):
        ids = _compiled.face_ids(
            x, y, w, scene.mesh.faces, cam.near, width=96, height=80, perspective=True, cull_backfaces=False, threads=threads
        )
        results.append(np.asarray(ids))
        _assert_agrees_with_jax(scene, results[-1])
    assert all(np.array_equal(r, results[0]) for r in results)


@needs_kernel
def test_faces_outside_the_image_rows_across_a_batch():
    # Faces wholly above the image, and below it on a height that is not a multiple of the
    # kernel's 16-row bands, meet no band; the kernel once counted them in one and left the
    # slot unfilled, holding the previous batch element's id. Batches in both orders, so that
    # each element reuses the other's lists; every element against exact rationals.
    width, height = 16, 21
    inside = [(1, 1), (7, 1), (4, 6), (8, 3), (15, 3), (12, 12), (2, 14), (9, 14), (5, 20)]
    moved = inside[:3] + [(8, -9), (15, -9), (12, -0.5), (2, 21.5), (9, 21.5), (5, 30)]
    faces = [(0, 1, 2), (3, 4, 5), (6, 7, 8)]
    # Orthographic, ortho_height = H: world (x, y) = (px - W/2, H/2 - py), exactly.
    cam = dp.Camera.orthographic((0, 0, 3), (0, 0, 0), ortho_height=float(height), width=width, height=height)

    def world(pix):  # vertices off the pixel grid: no centre within rounding of an edge (H = 21 is inexact)
        return jnp.array([[x - width / 2, height / 2 - y, 0.0] for x, y in pix])

    inside, moved = ([(x + 0.1234, y + 0.0567) for x, y in pix] for pix in (inside, moved))

    def ids(v):
        return dp.rasterize(dp.Scene(_raw_mesh(v, faces), cam, LIGHTS, 0.0), backend="compiled").face_id

    expect = {}
    for name, pix in (("inside", inside), ("moved", moved)):
        owners = _exact_owners(pix, faces, width, height)
        expect[name] = np.array([[o[0] if o else -1 for o in row] for row in owners])
    assert set(np.unique(expect["inside"])) == {-1, 0, 1, 2} and set(np.unique(expect["moved"])) == {-1, 0}
    for order in (("inside", "moved"), ("moved", "inside")):
        batch = np.asarray(jax.vmap(ids)(jnp.stack([world(inside if k == "inside" else moved) for k in order])))
        for k, name in enumerate(order):
            np.testing.assert_array_equal(batch[k], expect[name], err_msg=str(order))


def _zbuffer_call(height, width):
    """The kernel's FFI call made directly, with a side effect so that XLA calls it even for an empty image."""
    _compiled._register()
    call = jax.ffi.ffi_call(_compiled.TARGET, jax.ShapeDtypeStruct((height, width), jnp.int32), has_side_effect=True)
    x, y, w = jnp.array([0.0, 4.0, 0.0]), jnp.array([0.0, 0.0, 4.0]), jnp.ones(3)
    return call(x, y, w, jnp.array([[0, 1, 2]], jnp.int32), jnp.asarray(0.1), perspective=True, cull_backfaces=False,
                threads=np.int32(0))


@needs_kernel
def test_kernel_rejects_an_empty_image():
    owners = _exact_owners([(0, 0), (4, 0), (0, 4)], [(0, 1, 2)], 3, 3)
    np.testing.assert_array_equal(_zbuffer_call(3, 3), [[o[0] if o else -1 for o in row] for row in owners])
    for height, width in ((0, 5), (5, 0), (0, 0)):
        with pytest.raises(jax.errors.JaxRuntimeError, match=f"at least one row and one column, got {height} x {width}"):
            jax.block_until_ready(_zbuffer_call(height, width))


# Allocation failures under a limit on the address space, in a process of its own: each call
# allowed a little more room than the last, from too little for the kernel's lists to enough.
# Out of memory must come back as an error (a worker thread's bad_alloc once ended the process).
_OUT_OF_MEMORY = """
import resource, jax, jax.numpy as jnp
from diffphong import _compiled
H, MB = 16 << 20, 1 << 20  # one column, 2^20 bands: the kernel's per-band arrays are 4-8 MB
x, y, w = jnp.array([-1e9, 1e9, 0.5], jnp.float32), jnp.array([-1.0, -1.0, 3.0 * H], jnp.float32), jnp.ones(3, jnp.float32)
run = jax.jit(lambda x, y, w: _compiled.face_ids(x, y, w, jnp.array([[0, 1, 2]]), jnp.float32(0.1), width=1, height=H,
                                                 perspective=True, cull_backfaces=False, threads=2)).lower(x, y, w).compile()
outcomes = []
for extra in range(4, 72, 4):  # below 4 MB, XLA's own allocation of the result may fail
    ids = None
    vm = int(next(l for l in open("/proc/self/status") if l.startswith("VmSize")).split()[1]) * 1024
    resource.setrlimit(resource.RLIMIT_AS, (vm + 4 * H + extra * MB, resource.RLIM_INFINITY))
    try:
        ids = run(x, y, w)
        outcomes.append("ok" if int(ids[0, 0]) == 0 and int(ids[-1, 0]) == 0 else "wrong")
    except jax.errors.JaxRuntimeError as e:
        outcomes.append("oom" if "RESOURCE_EXHAUSTED: diffphong z-buffer: out of memory" in str(e) else str(e))
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    del ids
print(" ".join(outcomes))
"""


@needs_kernel
@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="reads /proc/self/status")
def test_kernel_out_of_memory_is_an_error_not_a_crash():
    import os
    import subprocess
    import sys

    # glibc would keep freed blocks and raise its mmap threshold, so that the address space
    # counted room already freed: with a fixed threshold and one arena it follows live memory.
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="1048576", MALLOC_ARENA_MAX="1")
    proc = subprocess.run([sys.executable, "-c", _OUT_OF_MEMORY], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    outcomes = proc.stdout.split()
    # The room grows from nothing to enough: some calls run out, the later ones draw.
    assert set(outcomes) == {"oom", "ok"} and outcomes[0] == "oom" and outcomes[-1] == "ok", outcomes


def _sphere(width=20, height=16):
    return _scene(dp.load_mesh(DATA / "sphere.obj"), (0.3, 0.4, 3.2), width=width, height=height)


def _with_vertices(mesh, vertices):
    m = _raw_mesh(vertices, mesh.faces)
    object.__setattr__(m, "vertex_normals", mesh.vertex_normals)
    return m


@needs_kernel
def test_render_gradients_with_the_compiled_backend():
    scene = _sphere()
    weights = jax.random.uniform(jax.random.PRNGKey(2), (16, 20, 3))

    # Visibility carries no gradient; barycentrics and depth are differentiated in JAX.
    def loss(vertices, eye, ra, rd, rs, h, pos, inten):
        cam = dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=50.0, width=20, height=16)
        s = dp.Scene(_with_vertices(scene.mesh, vertices), cam, dp.PointLights(pos, inten), 0.1)
        return jnp.sum(weights * dp.render(s, dp.Material(ra, rd, rs, h), backend="compiled"))

    args = (scene.mesh.vertices, scene.camera.eye, 0.2, jnp.array([0.5, 0.4, 0.3]), 0.4, 15.0, LIGHTS.position, LIGHTS.intensity)
    check_grads(loss, args, order=1, modes=("fwd", "rev"), eps=1e-6)


@needs_kernel
def test_no_retrace_for_new_values_of_the_same_shapes():
    traces = []

    @jax.jit
    def face_ids(scene):
        traces.append(1)
        return dp.rasterize(scene, backend="compiled").face_id

    mesh = dp.load_mesh(DATA / "sphere.obj")
    a = _scene(mesh, (0.3, 0.4, 3.2), width=40, height=30)
    cam = dp.Camera((0.5, -0.2, 2.9), (0.0, 0.1, 0.0), fov_y=40.0, width=40, height=30, near=0.01)
    b = dp.Scene(_with_vertices(mesh, mesh.vertices * 1.1), cam, LIGHTS, 0.3)
    ids_a, ids_b = np.asarray(face_ids(a)), np.asarray(face_ids(b))
    assert len(traces) == 1
    _assert_agrees_with_jax(a, ids_a)
    _assert_agrees_with_jax(b, ids_b)
    assert not np.array_equal(ids_a, ids_b)


@pytest.mark.parametrize("backend", ["compiled", "jax", "auto"])
def test_vmap_over_cameras_and_vertices(backend):
    if backend == "compiled" and not _compiled.available():
        pytest.skip("the compiled z-buffer is not built")
    mesh = dp.load_mesh(DATA / "torus.obj")
    eyes = jnp.array([[0.7, 1.1, 2.6], [2.0, 1.5, -1.0], [-1.0, 0.3, 2.2]])
    scales = jnp.array([1.0, 0.8, 1.2])

    def scene(eye, scale, near):
        cam = dp.Camera(eye, (0.0, 0.0, 0.0), fov_y=50.0, width=48, height=40, near=near)
        return dp.Scene(_with_vertices(mesh, mesh.vertices * scale), cam, LIGHTS, 0.1)

    def ids(eye, scale, near):
        return dp.rasterize(scene(eye, scale, near), backend=backend).face_id

    batch = np.asarray(jax.vmap(ids)(eyes, scales, jnp.array([1e-3, 1e-3, 10.0])))
    assert batch.shape == (3, 40, 48)
    assert np.all(batch[2] == -1)  # the third camera's near plane is beyond the torus
    for k in range(2):
        one = scene(eyes[k], scales[k], 1e-3)
        _assert_same_up_to_rounding(one, batch[k], _ids(one, backend))
    # Faces and near unbatched, so broadcast to the batch: vmap over the eye alone.
    eye_only = np.asarray(jax.vmap(lambda e: ids(e, 1.0, 1e-3))(eyes))
    one = scene(eyes[1], 1.0, 1e-3)
    _assert_same_up_to_rounding(one, eye_only[1], _ids(one, "jax"))


@needs_kernel
def test_any_float32_float64_mix_renders_the_same_picture():
    # The camera's default up is float64 under x64 while eye and mesh may be float32: the JAX
    # path once kept float32 depths in a float32 buffer and float64 ones in the samples, and
    # its scatter-min's rounding then matched no sample (nothing drawn).
    ref = _sphere()
    mesh32, cam32, lights32 = (_cast(t, np.float32) for t in (ref.mesh, ref.camera, LIGHTS))
    eye32 = dp.Camera(np.float32([0.3, 0.4, 3.2]), np.float32([0.0, 0.0, 0.0]), fov_y=50.0, width=20, height=16)
    assert eye32.eye.dtype == np.float32 and eye32.up.dtype == np.float64
    # Each of mesh, camera and lights in both dtypes (the reference is all float64).
    mixes = [(mesh32, cam32, lights32), (mesh32, eye32, LIGHTS), (ref.mesh, cam32, lights32)]
    material = dp.Material(0.2, 0.5, 0.4, 15.0)
    want, image = _ids(ref, "compiled"), np.asarray(dp.render(ref, material, backend="compiled"))
    assert np.sum(want >= 0) > 50

    @jax.jit
    def jax_path(scene):  # one program per mix: compilation is most of this test's time
        return dp.rasterize(scene, backend="jax").face_id, dp.render(scene, material, backend="jax")

    for k, (mesh, cam, lights) in enumerate(mixes):
        ids, got = jax_path(dp.Scene(mesh, cam, lights, 0.1))
        np.testing.assert_array_equal(np.asarray(ids), want, err_msg=f"mix {k}")
        np.testing.assert_allclose(np.asarray(got), image, atol=1e-5, err_msg=f"mix {k}")


def test_backend_jax_runs_without_the_kernel():
    scene = _sphere(width=24, height=18)
    lowered = jax.jit(lambda s: dp.rasterize(s, backend="jax").face_id).lower(scene).as_text()
    assert _compiled.TARGET not in lowered
    faces, _, margin = _ray_cast(scene.mesh, (0.3, 0.4, 3.2), 24, 18)
    clear = margin > 1e-7
    np.testing.assert_array_equal(_ids(scene, "jax")[clear], faces[clear])


@needs_kernel
def test_auto_uses_the_kernel_on_cpu():
    scene = _sphere(width=26, height=18)
    lowered = jax.jit(lambda s: dp.rasterize(s).face_id).lower(scene).as_text()
    assert _compiled.TARGET in lowered


def test_missing_kernel_warns_once_and_compiled_raises(monkeypatch):
    monkeypatch.setattr(_compiled, "_load", lambda: (None, "simulated: no such file"))
    _raster._warn_missing_kernel.cache_clear()
    try:
        # Shapes no other test uses, so that rasterize is traced afresh here.
        a, b = _sphere(width=11, height=13), _sphere(width=13, height=11)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ids_a, ids_b = _ids(a, "auto"), _ids(b, "auto")
        messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
        assert len(messages) == 1 and "C++17 compiler" in messages[0] and "simulated" in messages[0]
        np.testing.assert_array_equal(ids_a, _ids(a, "jax"))
        assert ids_b.shape == (11, 13) and np.any(ids_b >= 0)
        with pytest.raises(dp.OptionError, match="C\\+\\+17 compiler"):
            dp.rasterize(_sphere(width=12, height=12), backend="compiled")
    finally:
        _raster._warn_missing_kernel.cache_clear()


def test_bad_backend_and_dtype_raise():
    with pytest.raises(dp.OptionError, match="'auto', 'compiled', 'jax'"):
        dp.rasterize(_sphere(), backend="opengl")
    with pytest.raises(dp.OptionError, match="backend"):
        dp.render(_sphere(), dp.Material(0.1, 0.5), backend="cuda")
    x = jnp.zeros(3, jnp.float16)
    with pytest.raises(dp.OptionError, match="float32 and float64"):
        _compiled.face_ids(x, x, x, jnp.array([[0, 1, 2]]), 0.1, width=4, height=4, perspective=True, cull_backfaces=False)


def _reference_fragments(scene, face_id):
    """The per-pixel formula `_fragments` used before its per-face coefficients: corners
    gathered per pixel, each edge function from its own start vertex. Slow and plain."""
    camera, mesh = scene.camera, scene.mesh
    covered = face_id >= 0
    tri = mesh.faces[jnp.maximum(face_id, 0)]
    x, y, w = camera.to_pixels(mesh.vertices)
    x, y, w = x[tri], y[tri], w[tri]
    px, py = _raster.pixel_centres(camera, x.dtype)
    xn, yn = jnp.roll(x, -1, axis=-1), jnp.roll(y, -1, axis=-1)
    edge = (xn - x) * (py[..., None] - y) - (yn - y) * (px[..., None] - x)
    lam = jnp.roll(edge, -1, axis=-1)
    total = jnp.sum(lam, axis=-1, keepdims=True)
    lam = jnp.where(covered[..., None], lam / jnp.where(covered[..., None], total, 1), 0)
    safe_w = jnp.where(covered[..., None], w, 1)
    if camera.projection == "perspective":
        q = lam / safe_w
        qsum = jnp.sum(q, axis=-1, keepdims=True)
        bary = jnp.where(covered[..., None], q / jnp.where(covered[..., None], qsum, 1), 0)
        depth = jnp.where(covered, 1 / jnp.where(covered, qsum[..., 0], 1), jnp.inf)
    else:
        bary = lam
        depth = jnp.where(covered, jnp.sum(lam * safe_w, axis=-1), jnp.inf)
    return dp.Fragments(face_id=face_id, bary=bary, bary_screen=lam, depth=depth)


FRAGMENT_CASES = [
    ("sphere.obj", (0.7, 1.1, 2.6), "perspective"),
    ("torus.obj", (2.0, 1.5, -1.0), "perspective"),
    ("cone.obj", (0.0, 3.0, 0.01), "perspective"),
    ("cylinder.obj", (0.3, 2.0, 1.5), "orthographic"),
    ("torus.obj", (-1.0, 0.3, 2.2), "orthographic"),
]


@pytest.mark.parametrize("name,eye,projection", FRAGMENT_CASES)
def test_fragments_match_the_per_pixel_reference(name, eye, projection):
    mesh = dp.load_mesh(DATA / name)
    for dtype in (np.float64, np.float32):
        scene = _scene(mesh, eye, width=80, height=66, projection=projection, dtype=dtype)
        face_id = dp.rasterize(scene, backend="jax").face_id
        covered = np.asarray(face_id >= 0)
        assert 300 < covered.sum() < covered.size
        got = jax.jit(_raster._fragments)(scene, face_id)
        want = _reference_fragments(scene, face_id)
        for field in ("bary", "bary_screen", "depth"):
            assert getattr(got, field).shape == getattr(want, field).shape
            assert getattr(got, field).dtype == dtype
        np.testing.assert_array_equal(got.face_id, face_id)
        # Exact on the background; weights sum to one to rounding.
        assert np.all(np.asarray(got.bary)[~covered] == 0) and np.all(np.asarray(got.bary_screen)[~covered] == 0)
        assert np.all(np.isinf(np.asarray(got.depth)[~covered]))
        eps = np.finfo(dtype).eps
        for field in ("bary", "bary_screen"):
            np.testing.assert_allclose(np.sum(np.asarray(getattr(got, field))[covered], -1), 1, atol=8 * eps)
        if dtype == np.float64:
            for field in ("bary", "bary_screen", "depth"):
                g, w = np.asarray(getattr(got, field))[covered], np.asarray(getattr(want, field))[covered]
                np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)
        else:
            # The two formulas round differently, by up to ~1e-5 where the projection's own
            # rounding is amplified (slivers); against the float64 result (same face ids) the new
            # one must be as accurate as the old, at its worst pixel and on average.
            truth = _reference_fragments(_cast(scene, np.float64), face_id)
            for field in ("bary", "bary_screen", "depth"):
                t = np.asarray(getattr(truth, field))[covered]
                g, w = (np.abs(np.asarray(getattr(f, field), np.float64)[covered] - t) for f in (got, want))
                scale = np.max(np.abs(t))
                assert g.max() <= 1.25 * w.max() + 8 * eps * scale, field
                assert np.sqrt(np.mean(g**2)) <= 1.25 * np.sqrt(np.mean(w**2)) + eps * scale, field


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_fragment_gradients_through_rasterize_and_interpolate(projection):
    mesh = dp.load_mesh(DATA / "sphere.obj")
    base = _scene(mesh, (0.3, 0.4, 3.2), width=20, height=16, projection=projection)
    colours = jax.random.uniform(jax.random.PRNGKey(4), (mesh.vertices.shape[0], 3))
    weights = jax.random.uniform(jax.random.PRNGKey(5), (16, 20, 3))

    def loss(vertices, eye, zoom):
        cam = dp.Camera(eye, (0.0, 0.0, 0.0), fov_y=zoom, ortho_height=zoom / 20, width=20, height=16, projection=projection)
        s = dp.Scene(_with_vertices(base.mesh, vertices), cam, LIGHTS, 0.1)
        frags = dp.rasterize(s)
        rgb = dp.interpolate(colours, frags, s.mesh.faces)
        screen = dp.interpolate(colours, frags, s.mesh.faces, "screen")
        depth = jnp.where(frags.mask, frags.depth, 0)
        return jnp.sum(weights * rgb) + jnp.sum(weights[::-1] * screen) + jnp.sum(weights[..., 0] * depth)

    check_grads(loss, (base.mesh.vertices, base.camera.eye, 50.0), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_fragments_under_vmap_match_one_at_a_time():
    mesh = dp.load_mesh(DATA / "torus.obj")
    eyes = jnp.array([[0.7, 1.1, 2.6], [2.0, 1.5, -1.0]])

    def frags(eye):
        cam = dp.Camera(eye, (0.0, 0.0, 0.0), fov_y=50.0, width=36, height=30)
        return dp.rasterize(dp.Scene(mesh, cam, LIGHTS, 0.1))

    batch = jax.vmap(frags)(eyes)
    for k in range(2):
        one = frags(eyes[k])
        for field in ("face_id", "bary", "bary_screen", "depth"):
            np.testing.assert_allclose(getattr(batch, field)[k], getattr(one, field), rtol=1e-13, atol=1e-13)
