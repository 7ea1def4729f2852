"""Properties of the renderer and the fitter on random scenes (hypothesis, derandomized).

Only values are drawn, never shapes: every mesh has 42 vertices and 80 faces (an icosphere, a
random triangle soup or a flat grid, with degenerate and sliver faces), every image is 24x24 and
every scene has 3 lights, so `_render_all` compiles once per dtype and projection.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import diffphong as dp
import fitting

from helpers import CATALOG, case_scene, load_case_mesh

SIZE, NUM_LIGHTS = 24, 3
ICO = trimesh.creation.icosphere(subdivisions=1)
V, F = len(ICO.vertices), len(ICO.faces)  # 42, 80
COMBOS = [(s, sp, False) for s in dp.SHADINGS for sp in dp.SPECULARS]
COMBOS += [("flat", "phong", True), ("gouraud", "blinn", True), ("phong", "phong", True)]

PROPERTY = settings(max_examples=12, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


# Gradients through one combination per shading: each more would add a second of compilation.
GRADIENT_COMBOS = [("flat", "phong", True), ("gouraud", "blinn", False), ("phong", "phong", False)]


@eqx.filter_jit
def _render_all(scene, material):
    """Face ids, the images of `COMBOS` stacked, and d(sum of `GRADIENT_COMBOS` images)/d(material, lights)."""
    fragments = dp.rasterize(scene)
    images = jnp.stack([dp.shade(fragments, scene, material, s, sp, two_sided=t) for s, sp, t in COMBOS])

    def loss(material, lights):
        lit = eqx.tree_at(lambda s: s.lights, scene, lights)
        return sum(jnp.sum(dp.shade(fragments, lit, material, s, sp, two_sided=t)) for s, sp, t in GRADIENT_COMBOS)

    return fragments.face_id, images, jax.grad(loss, argnums=(0, 1))(material, scene.lights)


def _bound(scene, material) -> np.ndarray:
    """Ia ra + sum_i Ii (rd + rs), per channel: no pixel may be brighter."""
    f = lambda x: np.asarray(x, np.float64)  # noqa: E731
    return f(scene.ambient) * f(material.ra) + f(scene.lights.intensity).sum(0) * (f(material.rd) + f(material.rs))


# ---- strategies: a seed for the bulk values, hypothesis for the discrete choices ----

def _vertices_faces(draw, rng, kind):
    if kind == "sphere":
        bumps = draw(st.sampled_from([0.0, 0.05, 0.3]))
        v = ICO.vertices * (1 + bumps * rng.uniform(-1, 1, (V, 1)))
        f = np.array(ICO.faces)
    elif kind == "soup":  # random faces over random points: repeated indices make zero-area faces
        v, f = rng.uniform(-1, 1, (V, 3)), rng.integers(0, V, (F, 3))
    else:  # a jittered 7 x 6 grid in z = 0 (60 triangles, 20 zero-area ones to pad), turned at random
        y, x = np.mgrid[0:6, 0:7]
        v = np.stack([1.2 * (x.ravel() / 6 - 0.5), y.ravel() / 5 - 0.5, np.zeros(V)], axis=1)
        v[:, :2] += rng.uniform(-0.06, 0.06, (V, 2))
        quads = [(r * 7 + c, r * 7 + c + 1, r * 7 + c + 8, r * 7 + c + 7) for r in range(5) for c in range(6)]
        f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))] + [(k, k, k + 1) for k in range(20)])
        v = v @ _rotation(rng).T
    return v, f


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _spoil(draw, rng, v, f):
    """Collapse vertices onto others (degenerate faces) and pull some onto a line (slivers)."""
    v = v.copy()
    for _ in range(draw(st.integers(0, 6))):
        a, b = rng.integers(0, V, 2)
        v[a] = v[b]
    for _ in range(draw(st.integers(0, 6))):
        i, j, k = f[rng.integers(F)]
        if len({i, j, k}) == 3:
            thickness = 10.0 ** rng.uniform(-12, -3)
            v[k] = v[i] + rng.uniform() * (v[j] - v[i]) + thickness * rng.standard_normal(3)
    return v


def _camera(draw, rng, v, f, dtype, projection):
    faces = [t for t in f if np.linalg.norm(np.cross(v[t[1]] - v[t[0]], v[t[2]] - v[t[0]])) > 1e-3]
    if faces and draw(st.booleans()):  # grazing: the eye in the plane of a face, looking at it
        a, b, c = v[faces[rng.integers(len(faces))]]
        target = (a + b + c) / 3
        n = np.cross(b - a, c - a)
        along = np.cross(n, rng.standard_normal(3))
        eye = target + rng.uniform(2.5, 5) * along / np.linalg.norm(along)
    else:
        d = rng.standard_normal(3)
        eye = rng.uniform(2.5, 6) * d / np.linalg.norm(d)
        target = rng.uniform(-0.3, 0.3, 3)
    forward = (target - eye) / np.linalg.norm(target - eye)
    up = rng.standard_normal(3)
    if np.linalg.norm(np.cross(forward, up / np.linalg.norm(up))) < 0.1:
        up = np.cross(forward, [1.0, 0.0, 0.0]) if abs(forward[0]) < 0.9 else np.cross(forward, [0.0, 1.0, 0.0])
    c = lambda x: np.asarray(x, dtype)  # noqa: E731
    return dp.Camera(c(eye), c(target), c(up), c(rng.uniform(10, 120)), SIZE, SIZE, projection,
                     c(rng.uniform(0.5, 4)))


def _lights(draw, rng, v, f, dtype, modes):
    positions = []
    for mode in draw(st.lists(st.sampled_from(modes), min_size=NUM_LIGHTS, max_size=NUM_LIGHTS)):
        d = rng.standard_normal(3)
        if mode == "far":
            positions.append(rng.uniform(2, 100) * d / np.linalg.norm(d))
        elif mode == "inside":
            positions.append(rng.uniform(-0.3, 0.3, 3))
        elif mode == "on-vertex":
            positions.append(v[f[rng.integers(F), 0]])
        elif mode == "near-vertex":
            positions.append(v[f[rng.integers(F), 0]] + 1e-6 * d)
        else:  # on a face
            w = rng.dirichlet(np.ones(3))
            positions.append(w @ v[f[rng.integers(F)]])
    intensity = rng.uniform(0, 2, (NUM_LIGHTS, 3))
    intensity[rng.uniform(size=NUM_LIGHTS) < 0.15] = 0
    return dp.PointLights(np.asarray(positions, dtype), intensity.astype(dtype))


def _material(draw, rng, dtype, rs_zero=False):
    def coefficient():
        x = rng.uniform(0, 1.5, 3)
        return np.zeros(3) if draw(st.integers(0, 7)) == 0 else x

    h = draw(st.one_of(st.just(1.0), st.just(1000.0), st.floats(1.0, 1000.0)))
    rs = np.zeros(3) if rs_zero else coefficient()
    return dp.Material(coefficient().astype(dtype), coefficient().astype(dtype), rs.astype(dtype), dtype(h))


ALL_LIGHTS = ("far", "inside", "on-vertex", "near-vertex", "on-face")


@st.composite
def scenes(draw, dtype=np.float64, projection="perspective", kinds=("sphere", "soup"), spoil=True,
           light_modes=ALL_LIGHTS):
    """`(scene, material, parts)` with `parts` the raw arrays, for building variants."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(kinds))
    v, f = _vertices_faces(draw, rng, kind)
    if spoil:
        v = _spoil(draw, rng, v, f)
    mesh = dp.Mesh(v.astype(dtype), f)
    camera = _camera(draw, rng, v, f, dtype, projection)
    lights = _lights(draw, rng, v, f, dtype, light_modes)
    ambient = rng.uniform(0, 1, 3).astype(dtype)
    scene = dp.Scene(mesh, camera, lights, ambient)
    return scene, _material(draw, rng, dtype), dict(v=v, f=f)


# ---- the renderer ----

@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@PROPERTY
@given(data=st.data())
def test_images_are_finite_non_negative_bounded_and_black_outside(dtype, projection, data):
    scene, material, _ = data.draw(scenes(dtype, projection))
    face_id, images, grads = _render_all(scene, material)
    images, background = np.asarray(images), np.asarray(face_id) < 0
    assert images.dtype == dtype
    assert np.all(np.isfinite(images)) and np.all(images >= 0)
    assert np.all(images[:, background] == 0)
    # Unit vectors are unit to a few ulps, and x^h turns 1 + k eps into about 1 + h k eps.
    eps = np.finfo(dtype).eps
    bound = _bound(scene, material) * (1 + 8 * eps * (1 + float(material.h)))
    excess = images - bound
    assert np.all(excess <= 0), f"{excess.max()} above the bound {bound}"
    for leaf in jax.tree.leaves(grads):
        assert np.all(np.isfinite(np.asarray(leaf))), grads


def _agree(a, b, atol):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=atol)


@PROPERTY
@given(case=scenes(spoil=False, light_modes=("far", "inside")), data=st.data())
def test_translating_everything_changes_nothing(case, data):
    scene, material, parts = case
    shift = np.asarray(data.draw(st.lists(st.floats(-5, 5), min_size=3, max_size=3)))
    c, lights = scene.camera, scene.lights
    moved = dp.Scene(
        dp.Mesh(parts["v"] + shift, parts["f"]),
        dp.Camera(c.eye + shift, c.target + shift, c.up, c.fov_y, c.width, c.height, c.projection, c.ortho_height),
        dp.PointLights(lights.position + shift[None], lights.intensity),
        scene.ambient,
    )
    ids, images, _ = _render_all(scene, material)
    moved_ids, moved_images, _ = _render_all(moved, material)
    same = np.asarray(ids) == np.asarray(moved_ids)
    # Visibility may flip only on pixels whose centre is (to rounding) on an edge.
    assert np.sum(~same) <= max(3, 0.02 * np.sum(np.asarray(ids) >= 0))
    _agree(np.asarray(images)[:, same], np.asarray(moved_images)[:, same], 1e-9 * max(_bound(scene, material).max(), 1))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@PROPERTY
@given(data=st.data())
def test_scaling_the_light_scales_the_image(dtype, data):
    scene, material, _ = data.draw(scenes(dtype))
    c = dtype(10.0 ** data.draw(st.floats(-3, 3)))
    brighter = dp.Scene(scene.mesh, scene.camera, dp.PointLights(scene.lights.position, c * scene.lights.intensity),
                        c * scene.ambient)
    _, images, _ = _render_all(scene, material)
    _, scaled, _ = _render_all(brighter, material)
    eps = np.finfo(dtype).eps
    np.testing.assert_allclose(np.asarray(scaled), c * np.asarray(images), rtol=8 * eps,
                               atol=8 * eps * float(c) * _bound(scene, material).max())


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@PROPERTY
@given(data=st.data())
def test_the_order_of_the_lights_does_not_matter(dtype, data):
    scene, material, _ = data.draw(scenes(dtype))
    order = np.asarray(data.draw(st.permutations(range(NUM_LIGHTS))))
    lights = scene.lights
    permuted = dp.Scene(scene.mesh, scene.camera, dp.PointLights(lights.position[order], lights.intensity[order]),
                        scene.ambient)
    _, images, _ = _render_all(scene, material)
    _, again, _ = _render_all(permuted, material)
    _agree(images, again, 8 * np.finfo(dtype).eps * _bound(scene, material).max())


@PROPERTY
@given(case=scenes(projection="orthographic", kinds=("plane",), spoil=False), data=st.data())
def test_shadings_agree_on_a_plane_under_a_distant_light(case, data):
    scene, _, parts = case
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    v, f = parts["v"], parts["f"]
    normal = np.cross(v[f[0, 1]] - v[f[0, 0]], v[f[0, 2]] - v[f[0, 0]])
    normal /= np.linalg.norm(normal)
    # The camera on either side, at most 70 degrees from the normal; the light anywhere, 1e8 away.
    side = data.draw(st.sampled_from([1.0, -1.0]))
    across = np.cross(normal, rng.standard_normal(3))
    across /= np.linalg.norm(across)
    view = side * normal + np.tan(np.deg2rad(rng.uniform(0, 70))) * across
    centre = v.mean(0)
    camera = dp.Camera.orthographic(centre + 3 * view / np.linalg.norm(view), centre, up=np.cross(view, across),
                                    ortho_height=1.5, width=SIZE, height=SIZE)
    direction = rng.standard_normal(3)
    light = dp.PointLights(centre + 1e8 * direction / np.linalg.norm(direction), scene.lights.intensity[:1])
    lights = dp.PointLights(np.repeat(light.position, NUM_LIGHTS, 0), np.concatenate(
        [light.intensity, np.zeros((NUM_LIGHTS - 1, 3))]))
    flat = dp.Scene(scene.mesh, camera, lights, scene.ambient)
    material = _material(data.draw, rng, np.float64, rs_zero=True)
    ids, images, _ = _render_all(flat, material)
    covered = np.asarray(ids) >= 0
    assert covered.mean() > 0.1
    images = np.asarray(images)[:, covered]
    atol = 1e-6 * max(_bound(flat, material).max(), 1e-3)
    one_sided = [i for i, (_, _, two) in enumerate(COMBOS) if not two]
    two_sided = [i for i, (_, _, two) in enumerate(COMBOS) if two]
    for group in (one_sided, two_sided):
        for i in group[1:]:
            _agree(images[i], images[group[0]], atol)


# ---- the fitter ----

SPHERE_CASE = CATALOG[0]  # the unit icosphere, Phong shading, one white light, 40x40


@pytest.fixture(scope="module")
def sphere_scene():
    mesh = load_case_mesh(SPHERE_CASE)
    if mesh is None:
        pytest.skip(f"{SPHERE_CASE.mesh} not present")
    return case_scene(SPHERE_CASE, mesh)


@settings(max_examples=8, deadline=None, derandomize=True, database=None)
@given(ra=st.floats(0.05, 0.5), rd=st.floats(0.2, 1.0), rs=st.floats(0.2, 1.0), log_h=st.floats(np.log(2), np.log(200)),
       brightness=st.floats(-3, 3))
def test_refitting_a_render_recovers_the_material(sphere_scene, ra, rd, rs, log_h, brightness):
    scale = 10.0**brightness
    truth = dict(ra=ra * scale, rd=rd * scale, rs=rs * scale, h=float(np.exp(log_h)))
    target = np.asarray(dp.render(sphere_scene, dp.Material(**truth)))
    highlight = np.asarray(dp.render(sphere_scene, dp.Material(0.0, 0.0, truth["rs"], truth["h"])))
    assert highlight.max() > 0.05 * target.max()  # the highlight is in view
    result = fitting.fit(target, sphere_scene, model="gray")
    assert result.success, result.message
    for name, value in truth.items():
        assert abs(result.params[name] - value) < 1e-5 * value, (name, result.params, truth)


HOSTILE = ("huge", "tiny", "noise", "noise-scaled", "negative", "one-pixel", "mostly-nan", "some-inf")


def _hostile(scene, kind, exponent, seed):
    rng = np.random.default_rng(seed)
    clean = np.asarray(dp.render(scene, dp.Material(0.2, 0.6, 0.4, 20.0)))
    scale = 10.0**exponent
    return {
        "huge": clean * 10.0 ** abs(exponent),
        "tiny": clean * 10.0 ** -abs(exponent),
        "noise": rng.uniform(0, 1, clean.shape),
        "noise-scaled": rng.uniform(0, 1, clean.shape) * scale,
        "negative": -clean * scale,
        "one-pixel": np.where(np.arange(clean.size).reshape(clean.shape) == clean.argmax(), scale, 0.0),
        "mostly-nan": np.where(rng.uniform(size=clean.shape) < 0.97, np.nan, clean * scale),
        "some-inf": np.where(rng.uniform(size=clean.shape) < 0.1, np.inf, clean * scale),
    }[kind]


def _fit_or_refuse(target, scene):
    """The fit's result, or None where it refused the target with a `FitError`."""
    try:
        return fitting.fit(target, scene, model="gray")
    except fitting.FitError:
        return None


@settings(max_examples=12, deadline=None, derandomize=True, database=None)
@given(kind=st.sampled_from(HOSTILE), exponent=st.integers(-100, 100), seed=st.integers(0, 2**32 - 1))
def test_fit_never_claims_success_with_non_finite_parameters(sphere_scene, kind, exponent, seed):
    result = _fit_or_refuse(_hostile(sphere_scene, kind, exponent, seed), sphere_scene)
    if result is not None and result.success:
        assert all(np.isfinite(v) for v in result.params.values()), (kind, exponent, result.params)
        assert result.material is not None and np.isfinite(result.loss)


# Targets of extreme magnitude: the fit solves for target / scale (a power of two).

@pytest.mark.filterwarnings("error::RuntimeWarning")  # and tells the user nothing numpy's overflow would
@pytest.mark.parametrize("kind, exponent", [("huge", 154), ("noise-scaled", 200)])
def test_fit_survives_targets_whose_squares_overflow(sphere_scene, kind, exponent):
    result = _fit_or_refuse(_hostile(sphere_scene, kind, exponent, 0), sphere_scene)
    assert result is None or not result.success or all(np.isfinite(v) for v in result.params.values())


def test_refitting_a_dark_render_recovers_the_material(sphere_scene):
    truth = dict(ra=0.2e-5, rd=0.6e-5, rs=0.4e-5, h=20.0)
    result = fitting.fit(np.asarray(dp.render(sphere_scene, dp.Material(**truth))), sphere_scene)
    assert result.success, result.message
    for name, value in truth.items():
        assert abs(result.params[name] - value) < 1e-5 * value, (name, result.params)


def test_fit_does_not_claim_success_far_from_the_minimum(sphere_scene):
    target = _hostile(sphere_scene, "some-inf", -100, 0)
    result = fitting.fit(target, sphere_scene, model="gray")
    truth = dict(ra=0.2e-100, rd=0.6e-100, rs=0.4e-100)
    wrong = any(abs(result.params[n] - v) > 1e-3 * v for n, v in truth.items())
    assert not (result.success and wrong), (result.params, result.message)
