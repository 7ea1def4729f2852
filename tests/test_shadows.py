"""Cast shadows (issue 25, item 2): visibility against a slow numpy ray caster, the compiled kernel
against the pure-JAX path, each shading mode's shadow-ray origins, convex meshes, gradients, the fit."""

import numpy as np
import pytest
import trimesh
from jax.test_util import check_grads

import diffphong as dp
import fitting
from diffphong import _compiled, lighting

from helpers import blocked_by_hand

LIGHTS = dp.PointLights([[1.0, 4.0, 1.5], [-3.0, 1.5, 2.0]], [[1.0, 0.9, 0.8], [0.35, 0.3, 0.45]])
MATERIAL = dp.Material(0.2, (0.6, 0.5, 0.4), 0.4, 30.0)
SHADOWS = dp.RenderOptions(shadows=True)
needs_kernel = pytest.mark.skipif(not _compiled.available(), reason="the compiled kernel is not built here")


def _sphere_over_plane():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    n = 13  # a 12 x 12 grid of quads: vertices and faces in the shadow too (Gouraud, flat)
    x, z = np.meshgrid(np.linspace(-3, 3, n), np.linspace(-3, 3, n))
    grid = np.stack([x.ravel(), np.full(n * n, -1.2), z.ravel()], axis=1)
    k = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None]).ravel()
    faces = np.concatenate([np.stack([k, k + n, k + 1], 1), np.stack([k + 1, k + n, k + n + 1], 1)])
    return trimesh.util.concatenate([sphere, trimesh.Trimesh(grid, faces, process=False)])


def _tee():
    """A "T" of two boxes: a post and a bar across its top, which shades the post."""
    post = trimesh.creation.box((0.4, 2.0, 0.4))
    bar = trimesh.creation.box((2.0, 0.4, 0.8))
    bar.apply_translation((0, 1.2, 0))
    return trimesh.util.concatenate([post, bar])


# A third light per scene inside the mesh's bounding box (outside its solids): there the kernel's grid
# from the light does not apply and its bounding volume hierarchy answers.
INSIDE = {"sphere-over-plane": (1.5, -0.5, 1.0), "torus": (0.0, 0.0, 0.0), "tee": (0.7, 0.4, 0.3)}
SCENES = {
    "sphere-over-plane": _sphere_over_plane,
    "torus": lambda: trimesh.creation.torus(1.0, 0.35, major_sections=24, minor_sections=12).apply_transform(
        trimesh.transformations.rotation_matrix(0.7, (1, 0, 0))),
    "tee": _tee,
}


def _scene(tm: trimesh.Trimesh, size: int = 56, crease: float | None = None, inside=None) -> dp.Scene:
    mesh = dp.Mesh(np.asarray(tm.vertices, np.float64), np.asarray(tm.faces), crease_angle=crease)
    camera = dp.Camera.look_at(eye=(0.5, 1.8, 4.5), target=(0, 0, 0), fov_y=50, width=size, height=size)
    lights = LIGHTS
    if inside is not None:
        lights = dp.PointLights(np.concatenate([np.asarray(LIGHTS.position), [inside]]),
                                np.concatenate([np.asarray(LIGHTS.intensity), [[0.5, 0.5, 0.5]]]))
    return dp.Scene(mesh, camera, lights, 0.1)


def _reference_points(scene: dp.Scene, shading: str):
    """Shadow-ray origins, own faces and shading normals of a mode, written out with numpy from the
    module's rule: Phong at each covered pixel (lifted to the vertex tangent planes), Gouraud at the
    vertices, flat at the face centroids."""
    mesh = scene.mesh
    v, f, vn = (np.asarray(x, np.float64) for x in (mesh.vertices, mesh.faces, mesh.vertex_normals))
    f = f.astype(int)
    if shading == "gouraud":
        return v, -np.ones(len(v), int), vn, None
    if shading == "flat":
        centroid = v[f].mean(axis=1)
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        return centroid, np.arange(len(f)), n / np.linalg.norm(n, axis=1, keepdims=True), None
    frags = dp.rasterize(scene)
    covered = np.asarray(frags.face_id).reshape(-1) >= 0
    face = np.asarray(frags.face_id).reshape(-1)[covered]
    bary = np.asarray(frags.bary).reshape(-1, 3)[covered]
    corners, normals = v[f[face]], vn[f[face]]  # (P, 3, 3)
    p = np.einsum("pk,pkc->pc", bary, corners)
    below = np.einsum("pkc,pkc->pk", corners - p[:, None], normals)
    origin = p + np.einsum("pk,pkc->pc", bary * np.maximum(below, 0), normals)
    n = np.einsum("pk,pkc->pc", bary, normals)
    return origin, face, n / np.linalg.norm(n, axis=1, keepdims=True), covered


def _ours(scene: dp.Scene, shading: str, backend: str = "auto", options=SHADOWS, n_dot_l: bool = False):
    """Our visibility `(M, P)` at the mode's points (the weight with no falloff is the visibility), and
    with `n_dot_l` the terms' `N.L` there too."""
    options = options.replace(shading=shading)
    if shading == "gouraud":
        terms = lighting.vertex_geometry(scene, options, backend=backend)
    elif shading == "flat":
        terms = lighting.face_geometry(scene, options, backend)
    else:
        frags = dp.rasterize(scene)
        face, bary = lighting.pixel_samples(frags)
        covered = np.asarray(frags.face_id).reshape(-1) >= 0
        terms = lighting.point_geometry(scene, face, bary, options, covered=frags.mask.reshape(-1), backend=backend)
        terms = [np.asarray(t)[:, covered] for t in terms]
    return (np.asarray(terms[2]), np.asarray(terms[0])) if n_dot_l else np.asarray(terms[2])


@pytest.mark.parametrize("name", list(SCENES))
@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
def test_visibility_matches_the_ray_caster(name, shading):
    scene = _scene(SCENES[name](), inside=INSIDE[name])
    origin, skip, normal, _ = _reference_points(scene, shading)
    v = np.asarray(scene.mesh.vertices, np.float64)
    offset = 1e-5 * np.linalg.norm(v.max(axis=0) - v.min(axis=0))
    ours = _ours(scene, shading)
    agree, total, shadowed = 0, 0, 0
    for m, light in enumerate(np.asarray(scene.lights.position)):
        faces_light = np.einsum("pc,pc->p", normal, light - origin) > 0
        want = faces_light & ~blocked_by_hand(origin, skip, light, v, np.asarray(scene.mesh.faces), offset)
        got = ours[m] > 0
        active = faces_light  # where the light does not face the normal, the model's terms are 0 either way
        agree += int(np.sum((want == got) & active))
        total += int(np.sum(active))
        shadowed += int(np.sum(active & ~want))
    assert shadowed >= max(3, 0.02 * total), (name, shading, shadowed, total)  # the scene does shadow itself
    assert agree >= 0.999 * total, (agree, total)  # measured: every one agrees


@needs_kernel
@pytest.mark.parametrize("name", list(SCENES))
def test_the_compiled_kernel_and_the_jax_path_agree(name):
    scene = _scene(SCENES[name](), inside=INSIDE[name])
    for shading in ("phong", "gouraud", "flat"):
        a, b = _ours(scene, shading, "compiled"), _ours(scene, shading, "jax")
        assert np.sum(a != b) <= 2, (shading, int(np.sum(a != b)))  # measured: identical


@pytest.mark.parametrize("mesh", ["sphere.obj", "cylinder.obj"])
def test_a_convex_mesh_casts_no_shadow_on_itself(mesh):
    """Every shadow ray of the bundled (convex) meshes reaches its light, in each mode, the terminator
    points included (a plain test from the flat faces shadows 0.5-1.4% of the icosphere's pixels)."""
    loaded = dp.load_mesh(dp.DEFAULT_SCENE.with_name(mesh), crease_angle=30 if mesh == "cylinder.obj" else None)
    camera = dp.Camera.look_at(eye=(0.3, 1.2, 3.2), target=(0, 0, 0), fov_y=45, width=96, height=96)
    grazing = dp.PointLights([[3.0, 0.2, -1.0], [-2.0, 2.5, 0.5]], [[1.0, 1.0, 1.0], [0.5, 0.5, 0.5]])
    scene = dp.Scene(loaded, camera, grazing, 0.1)
    for shading in ("phong", "gouraud", "flat"):
        (lit, n_dot_l), plain = _ours(scene, shading, n_dot_l=True), _ours(scene, shading, options=dp.RenderOptions())
        faces_light = n_dot_l > 0
        assert faces_light.sum() > (1000 if shading == "phong" else 50)
        assert np.all(plain == 1) and np.all(lit[faces_light] == 1), shading  # no falloff: the weight is 1 where lit
        a = np.asarray(dp.render(scene, MATERIAL, shading=shading))
        b = np.asarray(dp.render(scene, MATERIAL, shading=shading, shadows=True))
        assert np.abs(a - b).max() <= 1e-13  # the fragments' path and the face-id path round differently
    if mesh == "sphere.obj":  # the control: from the flat faces' own points, the terminator shadows itself
        frags = dp.rasterize(scene)
        face, bary = lighting.pixel_samples(frags)
        m = scene.mesh
        position = sum(bary[k][None] * m.vertices.T[:, m.faces[face, k]] for k in range(3))
        n_dot_l = lighting.point_geometry(scene, face, bary, dp.RenderOptions())[0]
        active = (n_dot_l > 0) & frags.mask.reshape(-1)[None]
        plain = lighting.visibility(position, grazing.position, m.vertices, m.faces, face, active)
        assert int(np.sum(np.asarray(active) & (np.asarray(plain) == 0))) > 20  # measured 62 of 2,573


def test_each_mode_shadows_where_its_points_are():
    """On the sphere over the plane: Phong darkens the plane's pixels inside the shadow, Gouraud and
    flat follow their vertices and centroids, and the sphere's top stays lit in every mode."""
    scene = _scene(_sphere_over_plane(), size=64)
    one = dp.Scene(scene.mesh, scene.camera, dp.PointLights([[0.0, 5.0, 0.0]], 1.0), 0.0)  # straight above
    frags = dp.rasterize(one)
    face = np.asarray(frags.face_id)
    on_plane = face >= len(trimesh.creation.icosphere(subdivisions=2).faces)
    assert on_plane.sum() > 500
    for shading in ("phong", "gouraud", "flat"):
        plain = np.asarray(dp.render(one, MATERIAL, shading=shading)).sum(-1)
        lit = np.asarray(dp.render(one, MATERIAL, shading=shading, shadows=True)).sum(-1)
        dark = on_plane & (lit < plain - 1e-9)
        if shading == "phong":
            assert dark.sum() > 50  # the disc under the sphere
        else:  # the grid's vertices and centroids under the sphere are shadowed, and with them their faces
            assert dark.sum() > 20, shading
        top = (~on_plane) & (face >= 0) & (plain > np.percentile(plain[face >= 0], 90))
        assert top.sum() > 5 and np.allclose(lit[top], plain[top], rtol=1e-13, atol=0), shading


def test_gradients_with_shadows_are_exact_for_material_intensity_and_falloff():
    scene = _scene(_tee(), size=32)

    def image_sum(ra, rd, rs, h, intensity, attenuation):
        lights = dp.PointLights(LIGHTS.position, intensity, attenuation)
        s = dp.Scene(scene.mesh, scene.camera, lights, scene.ambient)
        return dp.render(s, dp.Material(ra, rd, rs, h), shading="phong", shadows=True).sum()

    import jax.numpy as jnp

    args = (jnp.float64(0.2), jnp.asarray([0.6, 0.5, 0.4]), jnp.float64(0.4), jnp.float64(20.0),
            jnp.asarray(LIGHTS.intensity), jnp.asarray([[0.5, 0.2, 0.1], [1.0, 0.1, 0.05]]))
    check_grads(image_sum, args, order=1, modes=["rev"], atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("shading", ["phong", "gouraud"])
def test_a_shadowed_target_needs_shadows_in_the_fit(shading):
    scene = _scene(_tee(), size=64, crease=30)
    target = np.asarray(dp.render(scene, MATERIAL, shading=shading, shadows=True))
    r = fitting.fit(target, scene, shading=shading, shadows=True, model="rgb")
    assert r.success, r.message
    assert r.params["h"] == pytest.approx(30.0, rel=1e-6) and r.params["rd_g"] == pytest.approx(0.5, rel=1e-7)
    assert r.options["shadows"] is True
    miss = fitting.fit(target, scene, shading=shading, model="rgb")
    assert not miss.success and not miss.explained
    assert any("shadows=True" in text for text in (miss.message, *miss.warnings)), (miss.message, miss.warnings)


def test_shadows_in_the_scene_file_and_on_the_command_line(tmp_path):
    from diffphong._cli import main
    from test_scene_file import write_scene

    path = write_scene(tmp_path, extra="[material]\nra = 0.1\nrd = 0.6\nrs = 0.3\nh = 20.0\n[render]\nshadows = true")
    assert dp.load_scene(path).options.shadows is True
    out = tmp_path / "x.exr"
    assert main(["render", str(path), "-o", str(out)]) == 0
    bad = write_scene(tmp_path, extra="[render]\nshadows = 'yes'", name="bad.toml")
    with pytest.raises(dp.SceneFileError, match="render.shadows must be"):
        dp.load_scene(bad)
    with pytest.raises(dp.OptionError, match="shadows"):
        dp.RenderOptions(shadows="yes")


def test_shadows_auto_adds_them_only_where_the_model_without_them_fails():
    tee = _scene(_tee(), size=64, crease=30)
    target = np.asarray(dp.render(tee, MATERIAL, shading="phong", shadows=True))
    r = fitting.fit(target, tee, shading="phong", shadows="auto", model="rgb")
    assert r.success and r.options["shadows"] is True and r.options["shadows_selected"].startswith("auto, with:")
    assert r.params["h"] == pytest.approx(30.0, rel=1e-6)
    ball = dp.Scene(dp.load_mesh(dp.DEFAULT_SCENE.with_name("sphere.obj")), tee.camera, LIGHTS, 0.1)  # convex
    target = np.asarray(dp.render(ball, MATERIAL, shading="phong", shadows=True))
    r = fitting.fit(target, ball, shading="phong", shadows="auto", model="rgb")
    assert r.success and r.options["shadows"] is False and r.options["shadows_selected"].startswith("auto, without:")


def test_float32_scenes_shadow_as_float64_ones():
    tee = _tee()
    s64 = _scene(tee, inside=INSIDE["tee"])
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    s32 = dp.Scene(dp.Mesh(f32(tee.vertices), np.asarray(tee.faces)),
                   dp.Camera.look_at(eye=f32((0.5, 1.8, 4.5)), target=f32((0, 0, 0)), up=f32((0, 1, 0)), fov_y=f32(50),
                                     width=56, height=56),
                   dp.PointLights(f32(s64.lights.position), f32(s64.lights.intensity)), f32(0.1))
    for shading in ("phong", "gouraud", "flat"):
        a, b = _ours(s32, shading), _ours(s64, shading)
        assert a.dtype == np.float32 and a.shape == b.shape
        assert np.mean(a == b) >= 0.995, (shading, float(np.mean(a == b)))  # rounding near edges only
        if _compiled.available():
            assert np.sum(_ours(s32, shading, "jax") != a) <= 2, shading


def test_the_renders_phong_shadows_are_the_fragments_ones():
    """`render` finds each pixel's barycentrics from one-hot interpolants on the face-id path; `shade` takes
    the fragments': the same shadows, up to rays within rounding of an edge."""
    scene = _scene(_sphere_over_plane(), size=64)
    for m in range(scene.lights.num_lights):
        one = dp.Scene(scene.mesh, scene.camera, dp.PointLights(scene.lights.position[m], 1.0), 0.0)
        diffuse = dp.Material(0.0, 1.0, 0.0, 1.0)
        lit = np.asarray(dp.render(one, diffuse, shading="phong", shadows=True))[..., 0]
        plain = np.asarray(dp.render(one, diffuse, shading="phong"))[..., 0]
        frags = dp.rasterize(one)
        covered = np.asarray(frags.face_id) >= 0
        visible = _ours(one, "phong")[0]  # the covered pixels, row-major
        faces_light = plain[covered] > 0
        assert faces_light.sum() > 1000 and np.sum(faces_light & (visible == 0)) > 100
        agree = (lit[covered] > 0) == (visible > 0)
        assert np.mean(agree[faces_light]) >= 0.999


def test_two_sided_gouraud_shadows_in_the_fit_terms_are_the_renders():
    """The underside of the plane, seen and lit from below, a box between the light and the plane: the fit's
    terms (diffuse part, rd = 1) equal the render at every pixel, back faces' shadows included."""
    from fitting._terms import shading_terms

    box = trimesh.creation.box((0.8, 0.4, 0.8))
    box.apply_translation((0.3, -2.2, 0.2))
    tm = trimesh.util.concatenate([_sphere_over_plane(), box])
    mesh = dp.Mesh(np.asarray(tm.vertices, np.float64), np.asarray(tm.faces))
    camera = dp.Camera.look_at(eye=(0.8, -4.0, 3.5), target=(0, -1.2, 0), fov_y=50, width=64, height=64)
    scene = dp.Scene(mesh, camera, dp.PointLights([[0.5, -4.5, 0.8]], 1.0), 0.0)
    options = dp.RenderOptions(shading="gouraud", two_sided=True, shadows=True)
    image = np.asarray(dp.render(scene, dp.Material(0.0, 1.0, 0.0, 1.0), options))[..., 0].reshape(-1)
    frags = dp.rasterize(scene)
    pixels = np.flatnonzero(np.asarray(frags.face_id).reshape(-1) >= 0)
    terms = shading_terms(frags, scene, pixels, options)
    plain = np.asarray(dp.render(scene, dp.Material(0.0, 1.0, 0.0, 1.0), options.replace(shadows=False)))
    assert np.sum(plain[..., 0].reshape(-1)[pixels] > image[pixels] + 1e-9) > 30  # the box shades the underside
    np.testing.assert_allclose(np.asarray(terms.diffuse)[0], image[pixels], rtol=1e-9, atol=1e-12)


def test_shadows_auto_beside_render_options():
    tee = _scene(_tee(), size=64, crease=30)
    target = np.asarray(dp.render(tee, MATERIAL, shading="phong", shadows=True))
    r = fitting.fit(target, tee, dp.RenderOptions(shading="phong"), shadows="auto", model="rgb")
    assert r.success and r.options["shadows"] is True


def test_a_scenes_visibility_is_cast_once_for_all_its_fits(monkeypatch):
    """Visibility is part of the terms computed once per scene: a second fit of the same scene object (another
    target, other counted pixels) casts no ray; another shading mode, another scene object do; every fit
    recovers its material, and two views of one mesh are fitted together with their own shadows."""
    from fitting import _problem

    calls = []
    program = _problem._visibility_program
    monkeypatch.setattr(_problem, "_visibility_program",
                        lambda *a, **k: calls.append(k["options"].shading) or program(*a, **k))
    scene = _scene(_tee(), size=48, crease=30)
    other = dp.Material(0.1, (0.3, 0.6, 0.2), 0.2, 12.0)
    half = np.ones((48, 48), bool)
    half[:, :24] = False  # the second fit of each mode counts other pixels
    for shading, material, mask in [("phong", MATERIAL, None), ("phong", other, half), ("gouraud", other, None),
                                    ("gouraud", MATERIAL, half)]:
        target = np.asarray(dp.render(scene, material, shading=shading, shadows=True))
        r = fitting.fit(target, scene, shading=shading, shadows=True, model="rgb", mask=mask)
        assert r.success, r.message
        assert r.params["h"] == pytest.approx(material.h, rel=1e-6)
    assert calls == ["phong", "gouraud"]
    side = dp.Scene(scene.mesh, dp.Camera.look_at(eye=(-3.5, 1.0, 3.0), target=(0, 0, 0), fov_y=50, width=40, height=40),
                    scene.lights, scene.ambient)
    targets = [np.asarray(dp.render(s, MATERIAL, shading="phong", shadows=True)) for s in (scene, side)]
    r = fitting.fit(targets, [scene, side], shading="phong", shadows=True, model="rgb")
    assert r.success and r.params["rd_b"] == pytest.approx(0.4, rel=1e-7), r.message
    assert calls == ["phong", "gouraud", "phong"]  # the side view's scene is new; the first view's is reused


@needs_kernel
def test_the_kernels_grid_cache_answers_only_for_the_same_mesh_and_lights():
    """The compiled kernel keeps the grids of recent meshes and lights: a mesh of the same shapes with one
    part moved, and lights moved by a little, must get their own visibility, not the cached one."""
    tm = _sphere_over_plane()
    moved = tm.copy()
    moved.vertices[:162] += (0.5, 0.0, -0.3)  # the icosphere's vertices: its shadow moves on the plane
    base = _scene(tm, size=40)
    lights = dp.PointLights(np.asarray(LIGHTS.position) + (1.0, 0.0, -1.0), LIGHTS.intensity)
    scenes = (base, _scene(moved, size=40), dp.Scene(base.mesh, base.camera, lights, base.ambient), base)
    for scene in scenes:
        compiled, reference = _ours(scene, "phong", "compiled"), _ours(scene, "phong", "jax")
        assert np.sum(compiled != reference) <= 2  # as the kernel and the JAX path agree on any scene
    # Each change moves shadows, so a cached grid answering for it would fail the check above.
    images = [np.asarray(dp.render(s, MATERIAL, shading="phong", shadows=True)) for s in scenes]
    assert np.array_equal(images[0], images[3])
    plain = [np.asarray(dp.render(s, MATERIAL, shading="phong")) for s in scenes[:3]]
    shadowed = [np.any(i < p - 1e-9, axis=-1) for i, p in zip(images, plain)]
    assert np.sum(shadowed[0] != shadowed[1]) > 50 and np.sum(shadowed[0] != shadowed[2]) > 50
