import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import diffphong as dp
from diffphong._raster import _fragments, coverage_count

from helpers import phong_reference, ray_cast

DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "meshes"

# One large triangle in the plane z = 0 facing +z; the camera on the z axis; odd image
# sizes so that the centre pixel's ray hits the origin exactly.
TRI_V = np.array([[-3.0, -3.0, 0.0], [3.0, -3.0, 0.0], [0.0, 3.0, 0.0]])
TRI_F = np.array([[0, 1, 2]])
C = 16  # centre pixel of a 33 x 33 image


def triangle_scene(light_pos=((0.0, 3.0, 4.0),), intensity=(1.0,), ambient=0.0, size=33):
    mesh = dp.Mesh(TRI_V, TRI_F)
    cam = dp.Camera.look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), fov_y=60.0, width=size, height=size)
    return dp.Scene(mesh, cam, dp.PointLights(np.array(light_pos), np.array(intensity)), ambient)


# At the origin: N = E = (0, 0, 1), L = (0, 3, 4) / 5, so N.L = 0.8, R = (0, -0.6, 0.8), R.E = 0.8,
# and H = normalize(L + E) = (0, 0.6, 1.8) / sqrt(3.6), N.H = 1.8 / sqrt(3.6).
NL, RE, NH = 0.8, 0.8, 1.8 / np.sqrt(3.6)


@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
def test_ambient_alone(shading):
    scene = triangle_scene(ambient=(0.5, 0.25, 1.0))
    img = dp.render(scene, dp.Material(ra=(0.2, 0.4, 0.6), rd=0.0, rs=0.0, h=1.0), shading=shading)
    np.testing.assert_allclose(img[C, C], [0.1, 0.1, 0.6], rtol=1e-12)


def test_diffuse_alone_scalar_and_rgb():
    scene = triangle_scene(intensity=((1.0, 0.5, 2.0),))
    img = dp.render(scene, dp.Material(ra=0.0, rd=0.5, rs=0.0, h=1.0))
    np.testing.assert_allclose(img[C, C], np.array([1.0, 0.5, 2.0]) * 0.5 * NL, rtol=1e-12)
    img = dp.render(triangle_scene(), dp.Material(ra=0.0, rd=(0.1, 0.2, 0.3), rs=0.0))
    np.testing.assert_allclose(img[C, C], np.array([0.1, 0.2, 0.3]) * NL, rtol=1e-12)


@pytest.mark.parametrize("specular,base", [("phong", RE), ("blinn", NH)])
@pytest.mark.parametrize("h", [1.0, 7.5, 100.0])
def test_specular_alone(specular, base, h):
    scene = triangle_scene(intensity=((2.0, 1.0, 0.5),))
    img = dp.render(scene, dp.Material(0.0, 0.0, rs=(0.3, 0.6, 0.9), h=h), specular=specular)
    np.testing.assert_allclose(img[C, C], np.array([2.0, 1.0, 0.5]) * np.array([0.3, 0.6, 0.9]) * base**h, rtol=1e-12)


def test_several_lights_sum():
    # The second light at (0, -3, 4) is the mirror image: the same N.L; R.E is the same by symmetry.
    scene = triangle_scene(light_pos=((0.0, 3.0, 4.0), (0.0, -3.0, 4.0), (0.0, 0.0, -4.0)), intensity=(1.0, 0.5, 9.0), ambient=0.1)
    mat = dp.Material(ra=0.3, rd=0.4, rs=0.5, h=3.0)
    img = dp.render(scene, mat)
    # The third light is behind the surface: no diffuse and no specular from it.
    expected = 0.1 * 0.3 + 1.5 * (0.4 * NL + 0.5 * RE**3)
    np.testing.assert_allclose(img[C, C], [expected] * 3, rtol=1e-12)


def test_flat_uses_centroid_and_face_normal():
    scene = triangle_scene(ambient=0.1)
    mat = dp.Material(0.3, 0.5, 0.4, 5.0)
    img = dp.render(scene, mat, shading="flat")
    centroid = TRI_V.mean(axis=0)
    expected = phong_reference(centroid, (0, 0, 1), (0, 0, 5), [(0, 3, 4)], [1.0], 0.1, 0.3, 0.5, 0.4, 5.0)
    covered = np.asarray(dp.rasterize(scene).mask)
    np.testing.assert_allclose(np.asarray(img)[covered], np.broadcast_to(expected, (covered.sum(), 3)), rtol=1e-12)


def _seed_scanline(p1, p2, p3, i1, i2, i3, xq, ys):
    """The seed's IA/IB/IQ for the scanline ys through a triangle with vertex 1 at the top or bottom.

    IA interpolates along edge 1-2, IB along edge 1-3 (ys between y1 and y2, y3).
    """
    (x1, y1), (x2, y2), (x3, y3) = p1, p2, p3
    ia = (i1 * (ys - y2) + i2 * (y1 - ys)) / (y1 - y2)
    ib = (i1 * (ys - y3) + i3 * (y1 - ys)) / (y1 - y3)
    xa = (x1 * (ys - y2) + x2 * (y1 - ys)) / (y1 - y2)
    xb = (x1 * (ys - y3) + x3 * (y1 - ys)) / (y1 - y3)
    return (ia * (xb - xq) + ib * (xq - xa)) / (xb - xa)


def test_screen_interpolation_is_the_seeds_scanline_rule():
    # A triangle whose vertex 1 is the top apex (smallest row) and 2, 3 share the bottom row,
    # so every scanline crosses edges 1-2 and 1-3. Orthographic, so screen = world x, y.
    w = h = 20
    cam = dp.Camera.orthographic((0, 0, 5), (0, 0, 0), ortho_height=2.0, width=w, height=h)
    # Pixel coordinates -> world: x = (px - 10) / 10, y = (10 - py) / 10.
    pix = np.array([[9.3, 1.7], [2.1, 18.6], [17.4, 18.6]])
    world = np.c_[(pix[:, 0] - 10) / 10, (10 - pix[:, 1]) / 10, np.zeros(3)]
    inten = np.array([0.2, 1.0, 3.0])
    mesh = dp.Mesh(world, np.array([[0, 2, 1]]))  # counter-clockwise in y-up world
    scene = dp.Scene(mesh, cam, dp.PointLights([[0.0, 0.0, 5.0]]), 0.0)
    frags = dp.rasterize(scene)
    out = np.asarray(dp.interpolate(jnp.asarray(inten)[:, None], frags, mesh.faces, "screen"))[..., 0]
    covered = np.asarray(frags.mask)
    assert covered.sum() > 50
    for i, j in zip(*np.nonzero(covered)):
        expected = _seed_scanline(pix[0], pix[1], pix[2], *inten, j + 0.5, i + 0.5)
        assert out[i, j] == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_gouraud_screen_mode_interpolates_vertex_intensities():
    scene = triangle_scene(ambient=0.2)
    mat = dp.Material(0.1, 0.5, 0.7, 4.0)
    frags = dp.rasterize(scene)
    img = np.asarray(dp.shade(frags, scene, mat, shading="gouraud", interpolation="screen"))
    vi = [phong_reference(v, (0, 0, 1), (0, 0, 5), [(0, 3, 4)], [1.0], 0.2, 0.1, 0.5, 0.7, 4.0) for v in TRI_V]
    lam = np.asarray(frags.bary_screen)
    expected = np.einsum("hwk,kc->hwc", lam, np.array(vi))
    np.testing.assert_allclose(img, expected * np.asarray(frags.mask)[..., None], rtol=1e-12, atol=1e-14)


def test_phong_shading_shows_a_highlight_that_gouraud_misses():
    scene = triangle_scene(light_pos=((0.0, 0.0, 5.0),))
    mat = dp.Material(0.0, 0.2, 1.0, 50.0)
    phong = np.asarray(dp.render(scene, mat, shading="phong"))
    gouraud = np.asarray(dp.render(scene, mat, shading="gouraud"))
    assert phong[C, C, 0] == pytest.approx(0.2 + 1.0, rel=1e-9)  # the mirror direction hits the eye
    assert gouraud[C, C, 0] < 0.2 + 0.05  # vertices see no highlight: interpolation misses it
    assert phong.max() > 5 * gouraud.max() - 0.8


def _sphere_scene(w=48, h=40, eye=(0.3, 0.4, 3.2), **mesh_kw):
    mesh = dp.load_mesh(DATA / "sphere.obj", **mesh_kw)
    cam = dp.Camera.look_at(eye, (0.0, 0.1, 0.0), fov_y=50.0, width=w, height=h)
    lights = dp.PointLights([[2.0, 2.0, 3.0], [-3.0, 0.7, 1.3]], [[1.0, 0.9, 0.8], [0.3, 0.4, 0.6]])
    return dp.Scene(mesh, cam, lights, (0.1, 0.1, 0.12))


@pytest.mark.parametrize("name", ["sphere.obj", "torus.obj", "cylinder.obj", "cone.obj"])
def test_closed_meshes_are_watertight(name):
    mesh = dp.load_mesh(DATA / name)
    for eye in [(0.3, 0.4, 3.2), (2.0, 1.5, -1.0), (0.0, 3.0, 0.01)]:
        cam = dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=55.0, width=64, height=56)
        scene = dp.Scene(mesh, cam, dp.PointLights([[1.0, 1.0, 1.0]]), 0.0)
        count = np.asarray(coverage_count(scene, cull_backfaces=True))
        assert count.max() <= 1 or name == "torus.obj"  # a torus folds over itself
        faces, _, _, margin = ray_cast(mesh.vertices, mesh.faces, eye, (0, 0, 0), (0, 1, 0), 55.0, 64, 56)
        ids = np.asarray(dp.rasterize(scene).face_id)
        # No holes: every pixel whose ray hits the mesh is covered.
        assert np.all(ids[faces >= 0] >= 0)
        assert np.all(ids[faces < 0] < 0) or np.sum((ids >= 0) & (faces < 0)) <= 2


def test_shared_diagonal_is_covered_exactly_once():
    # A square of two triangles whose shared diagonal passes through pixel centres.
    v = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    cam = dp.Camera.orthographic((0, 0, 3), (0, 0, 0), ortho_height=4.0, width=16, height=16)
    scene = dp.Scene(dp.Mesh(v, np.array([[0, 1, 2], [0, 2, 3]])), cam, dp.PointLights([[0, 0, 3.0]]), 0.0)
    count = np.asarray(coverage_count(scene))
    assert count.max() == 1
    assert count.sum() == 8 * 8  # the square spans pixel centres 4.5 .. 11.5 in both axes


@pytest.mark.parametrize("name", ["sphere.obj", "torus.obj"])
def test_rasterizer_agrees_with_a_ray_caster(name):
    mesh = dp.load_mesh(DATA / name)
    eye = (0.7, 1.1, 2.6)
    cam = dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=50.0, width=72, height=64)
    scene = dp.Scene(mesh, cam, dp.PointLights([[2.0, 2.0, 3.0]]), 0.1)
    frags = dp.rasterize(scene)
    faces, bary, depth, margin = ray_cast(mesh.vertices, mesh.faces, eye, (0, 0, 0), (0, 1, 0), 50.0, 72, 64)
    ids = np.asarray(frags.face_id)
    clear = margin > 1e-9
    assert clear.sum() > 1000
    assert np.array_equal(ids[clear], faces[clear])
    np.testing.assert_allclose(np.asarray(frags.bary)[clear], bary[clear], atol=1e-9)
    np.testing.assert_allclose(np.asarray(frags.depth)[clear], depth[clear], rtol=1e-9)
    # The shaded image against the seed's formula per pixel (Phong shading, 3D barycentrics).
    mat = dp.Material((0.3, 0.2, 0.1), (0.5, 0.6, 0.7), 0.4, 12.0)
    img = np.asarray(dp.shade(frags, scene, mat))
    v, n, f = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals), np.asarray(mesh.faces)
    for i, j in list(zip(*np.nonzero(clear)))[::37]:
        tri = f[faces[i, j]]
        p, nn = bary[i, j] @ v[tri], bary[i, j] @ n[tri]
        ref = phong_reference(p, nn, eye, [(2.0, 2.0, 3.0)], [1.0], 0.1, (0.3, 0.2, 0.1), (0.5, 0.6, 0.7), 0.4, 12.0)
        np.testing.assert_allclose(img[i, j], ref, rtol=1e-9)


def test_nothing_drawn_from_behind_the_camera():
    cam = dp.Camera.look_at((0, 0, 0), (0, 0, -1), fov_y=60.0, width=32, height=32)
    behind = dp.Mesh(np.array([[-1.0, -1, 2], [1.0, -1, 2], [0.0, 1, 2]]), np.array([[0, 1, 2]]))
    scene = dp.Scene(behind, cam, dp.PointLights([[0, 0, 1.0]]), 1.0)
    assert not np.asarray(dp.rasterize(scene).mask).any()
    crossing = dp.Mesh(np.array([[-1.0, -1, 2], [1.0, -1, -2], [0.0, 1, -2]]), np.array([[0, 1, 2]]))
    img = dp.render(dp.Scene(crossing, cam, dp.PointLights([[0, 0, 1.0]]), 1.0), dp.Material(1, 1, 1, 10))
    assert np.all(np.isfinite(np.asarray(img)))


def test_two_sided_lights_back_faces():
    scene = triangle_scene(light_pos=((0.0, 3.0, 4.0),))
    # Seen from behind: one-sided lighting uses the front normal (no light), two-sided flips it.
    cam = dp.Camera.look_at((0.0, 0.0, -5.0), (0, 0, 0), fov_y=60.0, width=33, height=33)
    back = dp.Scene(scene.mesh, cam, dp.PointLights([[0.0, 3.0, -4.0]]), 0.0)
    mat = dp.Material(0.0, 1.0, 0.0)
    for shading in dp.SHADINGS:
        one = np.asarray(dp.render(back, mat, shading=shading))
        two = np.asarray(dp.render(back, mat, shading=shading, two_sided=True))
        assert one.max() == 0
        if shading == "phong":
            assert two[C, C, 0] == pytest.approx(NL, rel=1e-12)
        assert two[C, C, 0] > 0.5


def test_float32_follows_inputs_and_matches_float64():
    scene64 = _sphere_scene()
    mat = dp.Material(0.2, 0.5, 0.4, 30.0)
    img64 = dp.render(scene64, mat)
    scene32 = jax.tree.map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, scene64)
    mat32 = jax.tree.map(lambda x: x.astype(jnp.float32), mat)
    img32 = dp.render(scene32, mat32)
    assert img64.dtype == jnp.float64 and img32.dtype == jnp.float32
    ids64, ids32 = dp.rasterize(scene64).face_id, dp.rasterize(scene32).face_id
    same = np.asarray(ids64 == ids32)
    assert same.mean() > 0.99
    np.testing.assert_allclose(np.asarray(img32)[same], np.asarray(img64)[same], atol=2e-4)


def test_jit_compiles_once_and_vmaps():
    traces = []

    @jax.jit
    def f(scene, mat):
        traces.append(1)
        return dp.render(scene, mat, shading="gouraud")

    scene = _sphere_scene()
    a = f(scene, dp.Material(0.2, 0.5, 0.4, 30.0))
    moved = dp.Scene(scene.mesh, dp.Camera.look_at((0.5, 0.2, 3.0), (0, 0, 0), fov_y=40.0, width=48, height=40), scene.lights, 0.3)
    b = f(moved, dp.Material(0.1, 0.2, 0.3, 5.0))
    assert len(traces) == 1
    assert not np.allclose(a, b)
    np.testing.assert_allclose(a, dp.render(scene, dp.Material(0.2, 0.5, 0.4, 30.0), shading="gouraud"), rtol=1e-12)
    hs = jnp.array([2.0, 20.0, 200.0])
    batch = jax.vmap(lambda h: dp.render(scene, dp.Material(0.2, 0.5, 0.4, h)))(hs)
    assert batch.shape == (3, 40, 48, 3)
    np.testing.assert_allclose(batch[1], dp.render(scene, dp.Material(0.2, 0.5, 0.4, 20.0)), rtol=1e-12)


@pytest.mark.parametrize("shading", dp.SHADINGS)
@pytest.mark.parametrize("specular", dp.SPECULARS)
def test_gradients_material_and_lights(shading, specular):
    scene = _sphere_scene(w=20, h=16)
    frags = dp.rasterize(scene)
    weights = jax.random.uniform(jax.random.PRNGKey(0), (16, 20, 3))

    def loss(ra, rd, rs, h, pos, inten, amb):
        s = dp.Scene(scene.mesh, scene.camera, dp.PointLights(pos, inten), amb)
        return jnp.sum(weights * dp.shade(frags, s, dp.Material(ra, rd, rs, h), shading, specular))

    args = (jnp.array([0.2, 0.3, 0.1]), 0.5, jnp.array([0.4, 0.3, 0.5]), 15.0, scene.lights.position, scene.lights.intensity, scene.ambient)
    check_grads(loss, args, order=1, modes=("fwd", "rev"), eps=1e-6)


@pytest.mark.parametrize("shading", dp.SHADINGS)
def test_gradients_vertex_positions_inside_faces(shading):
    scene = _sphere_scene(w=20, h=16)
    face_id = dp.rasterize(scene).face_id  # visibility held fixed, as nvdiffrast does
    mat = dp.Material(0.2, 0.5, 0.4, 15.0)
    weights = jax.random.uniform(jax.random.PRNGKey(1), (16, 20, 3))

    def loss(vertices, eye):
        mesh = dp.Mesh.__new__(dp.Mesh)
        for k, val in (("vertices", vertices), ("faces", scene.mesh.faces), ("vertex_normals", scene.mesh.vertex_normals), ("source_vertex", scene.mesh.source_vertex)):
            object.__setattr__(mesh, k, val)
        cam = dp.Camera.look_at(eye, scene.camera.target, fov_y=50.0, width=20, height=16)
        s = dp.Scene(mesh, cam, scene.lights, scene.ambient)
        return jnp.sum(weights * dp.shade(_fragments(s, face_id), s, mat, shading))

    check_grads(loss, (scene.mesh.vertices, scene.camera.eye), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_gradients_finite_with_no_highlight_and_huge_h():
    scene = triangle_scene(light_pos=((0.0, 0.0, -4.0),))  # light behind: no specular anywhere
    frags = dp.rasterize(scene)
    for h in (1.0, 1000.0):
        g = jax.grad(lambda h, rs: jnp.sum(dp.shade(frags, scene, dp.Material(0.1, 0.5, rs, h))), argnums=(0, 1))(h, 0.5)
        assert all(np.isfinite(float(x)) for x in g)
    lit = triangle_scene()
    g = jax.grad(lambda h: jnp.sum(dp.render(lit, dp.Material(0.1, 0.5, 0.5, h))))(1000.0)
    assert np.isfinite(float(g))
    img = dp.render(lit, dp.Material(0.1, 0.5, 0.5, 1000.0))
    assert np.all(np.isfinite(np.asarray(img)))


def test_bad_options_raise_with_the_valid_list():
    scene = triangle_scene()
    with pytest.raises(dp.OptionError, match="gouraud"):
        dp.render(scene, dp.Material(0.1, 0.1), shading="smooth")
    with pytest.raises(dp.OptionError, match="blinn"):
        dp.render(scene, dp.Material(0.1, 0.1), specular="cook")
    with pytest.raises(dp.OptionError, match="perspective"):
        dp.render(scene, dp.Material(0.1, 0.1), interpolation="linear")


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: dp.Camera.look_at((0, 0, 1), (0, 0, 1)), "eye == target"),
        (lambda: dp.Camera.look_at((0, 0, 1), (0, 0, 0), up=(0, 0, 1)), "parallel"),
        (lambda: dp.Camera.look_at((0, 0, 1), (0, 0, 0), fov_y=180.0), "fov_y"),
        (lambda: dp.Camera.look_at((0, 0, 1), (0, 0, 0), fov_y=0.0), "fov_y"),
        (lambda: dp.Camera.look_at((0, 0, 1), (0, 0, 0), width=0), "width"),
        (lambda: dp.Camera.look_at((0, 0, 1), (0, 0, 0), height=-3), "height"),
        (lambda: dp.Camera.look_at((0, 0, np.nan), (0, 0, 0)), "finite"),
        (lambda: dp.PointLights(np.zeros((2, 3)), np.ones(4)), r"\(2,\) or \(2, 3\)"),
        (lambda: dp.PointLights(np.zeros((2, 2))), r"\(M, 3\)"),
        (lambda: dp.PointLights(np.zeros((1, 3)), -1.0), "non-negative"),
        (lambda: dp.Material(-0.1, 0.5), "ra"),
        (lambda: dp.Material(0.1, np.nan), "rd"),
        (lambda: dp.Material(0.1, 0.5, 0.2, 0.5), "h must be"),
        (lambda: dp.Material(0.1, (0.5, 0.2)), "RGB"),
    ],
)
def test_bad_scene_values_raise(make, match):
    with pytest.raises(dp.DiffPhongError, match=match):
        make()


def test_ragged_light_and_material_values_raise_project_errors():
    with pytest.raises(dp.LightError, match="numeric"):
        dp.PointLights([[2, 2, 3], [-3, 1, 1]], [[1, 0.9, 0.8], 0.3])
    with pytest.raises(dp.MaterialError, match="rd"):
        dp.Material(0.1, [0.5, [0.2]])


def _render_cases():
    for shading in ("gouraud", "phong"):
        for interpolation in dp.INTERPOLATIONS:
            for projection in ("perspective", "orthographic"):
                yield shading, interpolation, projection


def _camera(projection, eye=(0.3, 0.4, 3.2), w=48, h=40):
    if projection == "orthographic":
        return dp.Camera.orthographic(eye, (0.0, 0.1, 0.0), ortho_height=2.6, width=w, height=h)
    return dp.Camera.look_at(eye, (0.0, 0.1, 0.0), fov_y=50.0, width=w, height=h)


@pytest.mark.parametrize("shading,interpolation,projection", list(_render_cases()))
@pytest.mark.parametrize("two_sided", [False, True])
def test_render_matches_shade_of_rasterize(shading, interpolation, projection, two_sided):
    # render interpolates from the face ids by per-face formulas; shade from the barycentrics.
    base = _sphere_scene()
    scene = dp.Scene(base.mesh, _camera(projection, eye=(0.3, 0.4, 0.5) if two_sided else (0.3, 0.4, 3.2)), base.lights, base.ambient)
    mat = dp.Material(0.2, (0.5, 0.4, 0.3), 0.4, 30.0)
    for specular in dp.SPECULARS:
        opts = dp.RenderOptions(shading, specular, interpolation, two_sided)
        img = np.asarray(dp.render(scene, mat, opts))
        ref = np.asarray(dp.shade(dp.rasterize(scene), scene, mat, opts))
        assert (ref > 0).mean() > 0.2
        np.testing.assert_allclose(img, ref, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("shading", ["gouraud", "phong"])
def test_render_float32_is_as_accurate_as_shade(shading):
    # Against float64 on the same face ids: the per-face formulas round no worse than the barycentrics.
    scene64 = _sphere_scene(w=96, h=80)
    mat = dp.Material(0.2, (0.5, 0.4, 0.3), 0.4, 30.0)
    scene32 = jax.tree.map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, scene64)
    mat32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), mat)
    frags = dp.rasterize(scene32)
    ref = np.asarray(dp.shade(_fragments(scene64, frags.face_id), scene64, mat, shading=shading))
    err_render = np.abs(np.asarray(dp.render(scene32, mat32, shading=shading), np.float64) - ref)
    err_shade = np.abs(np.asarray(dp.shade(frags, scene32, mat32, shading=shading), np.float64) - ref)
    # The ratio depends on the CPU's float32 rounding: phong's mean measured 1.13x on an AMD EPYC
    # (2026-12-17), at most 1.1x on the machines before.
    assert err_render.max() <= 1.25 * err_shade.max() and err_render.mean() <= 1.25 * err_shade.mean()


@pytest.mark.parametrize("shading,interpolation,projection", list(_render_cases()))
def test_render_gradients_vertices_normals_camera_material_lights(shading, interpolation, projection):
    from diffphong._shading import _shade_faces

    base = _sphere_scene(w=20, h=16)
    face_id = dp.rasterize(dp.Scene(base.mesh, _camera(projection, w=20, h=16), base.lights, base.ambient)).face_id
    weights = jax.random.uniform(jax.random.PRNGKey(3), (16, 20, 3))
    opts = dp.RenderOptions(shading, "phong", interpolation, True)

    def loss(vertices, normals, eye, ra, rd, rs, h, pos, inten):
        mesh = dp.Mesh.__new__(dp.Mesh)
        for k, val in (("vertices", vertices), ("faces", base.mesh.faces), ("vertex_normals", normals), ("source_vertex", base.mesh.source_vertex)):
            object.__setattr__(mesh, k, val)
        s = dp.Scene(mesh, _camera(projection, eye=eye, w=20, h=16), dp.PointLights(pos, inten), base.ambient)
        return jnp.sum(weights * _shade_faces(face_id, s, dp.Material(ra, rd, rs, h), opts))

    args = (base.mesh.vertices, base.mesh.vertex_normals, jnp.asarray(base.camera.eye), 0.2, jnp.array([0.5, 0.4, 0.3]), 0.4, 15.0,
            base.lights.position, base.lights.intensity)
    check_grads(loss, args, order=1, modes=("fwd", "rev"), eps=1e-6)


def test_material_from_host_values_matches_one_from_device_arrays():
    """Host numbers take `Material`'s host path (checked on the host, one transfer): the same
    values and dtypes as the same numbers given as JAX arrays; bad ones raise naming the field."""
    for values in [(0.1, 0.5, 0.2, 4.0), (np.float32(0.1), np.array([0.5, 0.4, 0.3], np.float32), 0, np.float32(7)),
                   (1, [0.5, 0.4, 0.3], (0.2,), 2)]:
        host = dp.Material(*values)
        device = dp.Material(*(jnp.asarray(v) for v in values))
        for name in ("ra", "rd", "rs", "h"):
            a, b = getattr(host, name), getattr(device, name)
            assert isinstance(a, jax.Array) and a.shape == b.shape and a.dtype == b.dtype, name
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for make, match in [(lambda: dp.Material("red", 0.5), "ra must be a number"),
                        (lambda: dp.Material(0.1, 0.5, np.ones((2, 2))), "rs must be a scalar or an RGB"),
                        (lambda: dp.Material(0.1, 0.5, 0.1, (2.0, 3.0)), "h must be a scalar"),
                        (lambda: dp.Material(0.1, 0.5, 0.1, np.inf), "h must be finite"),
                        (lambda: dp.Material(0.1, 0.5, -0.1), "rs must be finite and >= 0")]:
        with pytest.raises(dp.MaterialError, match=match):
            make()


def test_samples_antialias_by_the_mean_over_each_footprint():
    """`render(samples=k)`: the mean of a k x k grid of point samples over each pixel. Against
    (1) the block means of the same scene rendered at k times the size (numpy), and (2) the
    exact covered area of each pixel under a straight edge (a slow fine-grid integral): an
    orthographic view of a large triangle lit by ambient alone (value 1 where covered)."""
    k, w, h = 4, 24, 16
    cam = dp.Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), projection="orthographic", ortho_height=2.0, width=w, height=h)
    slope, offset = 0.37, 0.11  # the edge y = slope x + offset crosses the view at an angle
    verts = np.array([[-10.0, -10 * slope + offset, 0.0], [10.0, 10 * slope + offset, 0.0], [0.0, -100.0, 0.0]])
    scene = dp.Scene(dp.Mesh(verts, np.array([[0, 2, 1]])), cam, dp.PointLights([[0.0, 0.0, 5.0]], [0.0]), 1.0)
    material = dp.Material(ra=1.0, rd=0.0, rs=0.0, h=1.0)
    image = np.asarray(dp.render(scene, material, samples=k))[..., 0]
    big = dp.Scene(scene.mesh, dp.Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), projection="orthographic", ortho_height=2.0,
                                         width=k * w, height=k * h), scene.lights, 1.0)
    blocks = np.asarray(dp.render(big, material))[..., 0].reshape(h, k, w, k).mean(axis=(1, 3))
    np.testing.assert_allclose(image, blocks, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(dp.render(scene, material, samples=1)), np.asarray(dp.render(scene, material)))
    # The exact area under the edge, per pixel: a 200 x 200 grid of points in each footprint.
    px = 2.0 / h  # world units per pixel (ortho_height / height; square pixels)
    n = 200
    sub = (np.arange(n) + 0.5) / n
    j, i = np.meshgrid(np.arange(w), np.arange(h))
    x = (-w / 2 + j[..., None, None] + sub[None, None, None, :]) * px
    y = (h / 2 - i[..., None, None] - sub[None, None, :, None]) * px
    area = np.mean(y < slope * x + offset, axis=(2, 3))
    partial = (area > 0) & (area < 1)
    assert partial.sum() >= w  # the edge crosses every column
    err = np.abs(image - area)
    assert err.max() <= 0.1 and err[partial].mean() < 0.03, (err.max(), err[partial].mean())  # 0.047, 0.018
    with pytest.raises(dp.OptionError, match="samples"):
        dp.render(scene, material, samples=0)
