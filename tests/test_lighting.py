"""The lighting module (structure-of-arrays) and `RenderOptions`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import phong_reference
from jax.test_util import check_grads

import diffphong as dp
from diffphong._options import options_of
from diffphong import _lighting as lighting

DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "data" / "meshes"
LIGHT_POS = np.array([[2.0, 2.0, 3.0], [-3.0, 0.7, 1.3], [0.3, -2.5, 2.5]])
LIGHT_INT = np.array([[1.0, 0.9, 0.8], [0.3, 0.4, 0.6], [0.5, 0.5, 0.5]])
MAT = dict(ra=(0.3, 0.2, 0.1), rd=(0.5, 0.6, 0.7), rs=(0.4, 0.45, 0.5), h=12.0)


def _points(n: int, seed: int = 0):
    """Points on a unit sphere, their outward normals, and an eye outside it."""
    rng = np.random.default_rng(seed)
    normal = rng.standard_normal((n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return normal.copy(), normal, np.array([0.4, 0.8, 3.0])


# 40,000 points: past the sizes (16,385 float32, 32,769 float64) where jax 0.10.2's CPU backend
# miscompiles small reductions over the short axis of long arrays.
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("specular", dp.SPECULARS)
def test_radiance_matches_the_seeds_formula_at_many_points(dtype, specular):
    position, normal, eye = _points(40_000)
    view = (eye - position) / np.linalg.norm(eye - position, axis=1, keepdims=True)
    m = dp.Material(**MAT)

    @jax.jit
    def image(position, normal, view, light_pos, light_int):
        n_dot_l, base = lighting.geometry(position, normal, view, light_pos, specular)
        return lighting.radiance(n_dot_l, base, light_int, jnp.asarray([0.1, 0.1, 0.12], dtype),
                                 m.ra.astype(dtype), m.rd.astype(dtype), m.rs.astype(dtype), m.h.astype(dtype))

    f = lambda x: jnp.asarray(x, dtype)
    out = np.asarray(image(f(position.T), f(normal.T), f(view.T), f(LIGHT_POS), f(LIGHT_INT)))
    assert out.shape == (3, 40_000) and out.dtype == dtype
    rtol, atol = (1e-12, 1e-14) if dtype == np.float64 else (2e-5, 1e-6)
    for p in range(7, 40_000, 97):
        ref = phong_reference(position[p], normal[p], eye, LIGHT_POS, LIGHT_INT, (0.1, 0.1, 0.12), specular=specular, **MAT)
        np.testing.assert_allclose(out[:, p], ref, rtol=rtol, atol=atol, err_msg=f"point {p}")


def test_geometry_terms_by_hand():
    # N = E = z, one light at (0, 3, 4): N.L = 0.8, R.E = 0.8, N.H = 1.8 / sqrt(3.6); a light
    # below the surface gives N.L < 0 and no specular base.
    z = jnp.array([[0.0], [0.0], [1.0]])
    lights = jnp.array([[0.0, 3.0, 4.0], [0.0, 3.0, -4.0]])
    nl, re = lighting.geometry(jnp.zeros((3, 1)), z, z, lights, "phong")
    _, nh = lighting.geometry(jnp.zeros((3, 1)), z, z, lights, "blinn")
    np.testing.assert_allclose(nl[:, 0], [0.8, -0.8], rtol=1e-15)
    np.testing.assert_allclose(re[:, 0], [0.8, 0.0], rtol=1e-15)
    np.testing.assert_allclose(nh[:, 0], [1.8 / np.sqrt(3.6), 0.0], rtol=1e-15)


def test_specular_sum_and_its_h_derivative():
    coef = jnp.array([[[1.0, 2.0]] * 3, [[0.5, 0.0]] * 3])  # (J=2, 3, P=2)
    base = jnp.array([[0.5, 0.0], [0.25, 0.9]])
    s, ds = lighting.specular_sum_and_derivative(coef, base, 3.0)
    np.testing.assert_allclose(s[0], [0.5**3 + 0.5 * 0.25**3, 0.0], rtol=1e-15)
    np.testing.assert_allclose(ds[0], [0.5**3 * np.log(0.5) + 0.5 * 0.25**3 * np.log(0.25), 0.0], rtol=1e-14)
    np.testing.assert_allclose(lighting.specular_sum(coef, base, 3.0), s, rtol=1e-15)
    fd = (lighting.specular_sum(coef, base, 3.0 + 1e-6) - lighting.specular_sum(coef, base, 3.0 - 1e-6)) / 2e-6
    np.testing.assert_allclose(ds, fd, rtol=1e-8, atol=1e-12)


def test_float32_images_past_sixteen_thousand_pixels_match_float64():
    mesh = dp.load_mesh(DATA / "sphere.obj")
    cam = dp.Camera.look_at((0.3, 0.4, 3.2), (0.0, 0.1, 0.0), fov_y=50.0, width=144, height=136)
    scene64 = dp.Scene(mesh, cam, dp.PointLights(LIGHT_POS, LIGHT_INT), (0.1, 0.1, 0.12))
    scene32 = jax.tree.map(lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, scene64)
    mat64 = dp.Material(**MAT)
    mat32 = jax.tree.map(lambda x: x.astype(jnp.float32), mat64)
    same = np.asarray(dp.rasterize(scene64).face_id == dp.rasterize(scene32).face_id)
    for shading in dp.SHADINGS:
        img64 = np.asarray(dp.render(scene64, mat64, shading=shading))
        img32 = np.asarray(dp.render(scene32, mat32, shading=shading))
        assert img32.dtype == np.float32
        np.testing.assert_allclose(img32[same], img64[same], atol=2e-4, err_msg=shading)


def test_render_options_defaults_and_validation():
    o = dp.RenderOptions()
    assert (o.shading, o.specular, o.interpolation, o.two_sided) == ("phong", "phong", "perspective", False)
    assert jax.tree.leaves(dp.RenderOptions("flat", "blinn", "screen", True)) == []
    for kwargs, valid in [
        (dict(shading="smooth"), "'flat', 'gouraud', 'phong'"),
        (dict(specular="cook"), "'phong', 'blinn'"),
        (dict(interpolation="linear"), "'perspective', 'screen'"),
        (dict(two_sided="yes"), "False, True"),
    ]:
        with pytest.raises(dp.OptionError, match=valid):
            dp.RenderOptions(**kwargs)
        with pytest.raises(dp.OptionError, match=valid):  # the cached constructor and replace() check too
            options_of(**kwargs)
        with pytest.raises(dp.OptionError, match=valid):
            o.replace(**kwargs)
    with pytest.raises(dp.OptionError, match="False, True"):  # unhashable: not cached, still checked
        options_of(two_sided=[True])


def test_cached_options_are_the_constructors_values_one_instance_each():
    """`options_of` (what the fitter builds its options with) equals `RenderOptions(**fields)`
    and returns one instance per distinct value; `replace` goes through it."""
    for fields in [{}, dict(shading="flat"), dict(specular="blinn", two_sided=True),
                   dict(shading="gouraud", specular="phong", interpolation="screen", two_sided=False)]:
        a = options_of(**fields)
        assert a == dp.RenderOptions(**fields) and a.as_dict() == dp.RenderOptions(**fields).as_dict()
        assert options_of(**fields) is a
    o = dp.RenderOptions("flat", "blinn", "screen", True)
    assert o.replace(shading="phong", specular=None) == dp.RenderOptions("phong", "blinn", "screen", True)
    assert o.replace() == o


def test_render_takes_options_or_keywords_but_not_both_disagreeing():
    mesh = dp.load_mesh(DATA / "torus.obj")
    cam = dp.Camera.look_at((0.2, 2.5, 1.5), (0.0, 0.0, 0.0), fov_y=50.0, width=24, height=20)
    scene = dp.Scene(mesh, cam, dp.PointLights(LIGHT_POS[:2], LIGHT_INT[:2]), 0.1)
    mat = dp.Material(**MAT)
    opts = dp.RenderOptions("gouraud", "blinn", "screen", True)
    by_keywords = dp.render(scene, mat, shading="gouraud", specular="blinn", interpolation="screen", two_sided=True)
    np.testing.assert_array_equal(dp.render(scene, mat, opts), by_keywords)
    np.testing.assert_array_equal(dp.render(scene, mat, opts, shading="gouraud"), by_keywords)  # agrees: fine
    frags = dp.rasterize(scene)
    # render interpolates from the face ids by per-face formulas, shade from the barycentrics.
    np.testing.assert_allclose(dp.shade(frags, scene, mat, opts), by_keywords, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(dp.shade(frags, scene, mat, "flat"), dp.render(scene, mat, shading="flat"))
    with pytest.raises(dp.OptionError, match="two_sided"):
        dp.render(scene, mat, opts, two_sided=False)
    with pytest.raises(dp.OptionError, match="specular"):
        dp.shade(frags, scene, mat, opts, specular="phong")
    with pytest.raises(dp.OptionError, match="RenderOptions"):
        dp.render(scene, mat, {"shading": "flat"})


def test_equal_options_share_one_compilation():
    traces = []

    @eqx.filter_jit
    def f(scene, mat, options):
        traces.append(1)
        return dp.render(scene, mat, options)

    mesh = dp.load_mesh(DATA / "sphere.obj")
    cam = dp.Camera.look_at((0.3, 0.4, 3.2), (0.0, 0.0, 0.0), fov_y=50.0, width=16, height=12)
    scene = dp.Scene(mesh, cam, dp.PointLights(LIGHT_POS[:1], LIGHT_INT[:1]), 0.1)
    f(scene, dp.Material(**MAT), dp.RenderOptions(shading="flat"))
    f(scene, dp.Material(0.1, 0.2, 0.3, 4.0), dp.RenderOptions(shading="flat"))
    assert len(traces) == 1
    f(scene, dp.Material(**MAT), dp.RenderOptions(shading="gouraud"))
    assert len(traces) == 2


def test_the_models_jacobian_matches_finite_differences():
    from fitting._model import get_model, predict
    from fitting._terms import shading_terms

    mesh = dp.load_mesh(DATA / "sphere.obj")
    cam = dp.Camera.look_at((0.3, 0.4, 3.2), (0.0, 0.0, 0.0), fov_y=50.0, width=20, height=16)
    scene = dp.Scene(mesh, cam, dp.PointLights(LIGHT_POS, LIGHT_INT), 0.1)
    frags = dp.rasterize(scene)
    pixels = np.flatnonzero(np.asarray(frags.mask))
    for shading in ("phong", "gouraud"):
        terms = shading_terms(frags, scene, pixels, dp.RenderOptions(shading=shading))
        for name, theta in [("gray", [0.2, 0.5, 0.4, 15.0]), ("rgb-white-specular", [0.2, 0.3, 0.1, 0.5, 0.6, 0.7, 0.4, 15.0])]:
            model = get_model(name)
            check_grads(lambda th, model=model, terms=terms: predict(model, terms, th), (jnp.asarray(theta),), order=1, modes=("fwd",), eps=1e-6)
