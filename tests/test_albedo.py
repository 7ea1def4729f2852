"""Albedo that varies over the surface (issue 27, item 1): texture lookups by hand, each shading mode
against the model written per pixel, per-vertex colours against the seed's Gouraud rule, texel
gradients against finite differences, and the bad input refused."""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import diffphong as dp
import fitting
from diffphong._albedo import evaluate

TEXTURE = np.arange(18, dtype=np.float64).reshape(2, 3, 3) / 17  # (Ht, Wt) = (2, 3)
RA, RS, H = 0.25, 0.4, 20.0


def _sphere_scene(size: int = 32) -> dp.Scene:
    loaded = dp.load_scene(dp.DEFAULT_SCENE)
    camera = dp.Camera.look_at(eye=(0.3, 0.8, 3.2), target=(0, 0, 0), fov_y=40, width=size, height=size)
    return dp.Scene(loaded.scene.mesh, camera, loaded.scene.lights, loaded.scene.ambient)


def _lookup_at(uv, wrap="repeat"):
    """`evaluate` of the 2x3 `TEXTURE` at one point of a face whose three corners share `uv`."""
    albedo = dp.Albedo.texture(TEXTURE, np.broadcast_to(np.asarray(uv, float), (1, 3, 2)), wrap=wrap)
    bary = jnp.asarray([[0.2], [0.3], [0.5]])
    return np.asarray(evaluate(albedo, jnp.zeros((1, 3), jnp.int32), jnp.zeros(1, jnp.int32), bary))[:, 0]


def test_texture_lookup_is_bilinear_by_hand():
    t = TEXTURE
    # A texel's centre: (j + 0.5) / Wt, 1 - (i + 0.5) / Ht.
    np.testing.assert_allclose(_lookup_at([0.5 / 3, 0.75]), t[0, 0], atol=1e-15)
    np.testing.assert_allclose(_lookup_at([2.5 / 3, 0.25]), t[1, 2], atol=1e-15)
    # Halfway between two columns, and a general point: x = u Wt - 0.5 = 0.25, y = (1 - v) Ht - 0.5 = 0.75.
    np.testing.assert_allclose(_lookup_at([2 / 3, 0.25]), (t[1, 1] + t[1, 2]) / 2, atol=1e-15)
    by_hand = 0.25 * 0.75 * t[0, 0] + 0.25 * 0.25 * t[0, 1] + 0.75 * 0.75 * t[1, 0] + 0.75 * 0.25 * t[1, 1]
    np.testing.assert_allclose(_lookup_at([0.75 / 3, 1 - 1.25 / 2]), by_hand, atol=1e-15)
    # The left border (x = -0.5): repeat mixes the last column in, clamp holds the first.
    np.testing.assert_allclose(_lookup_at([0.0, 0.75]), (t[0, 2] + t[0, 0]) / 2, atol=1e-15)
    np.testing.assert_allclose(_lookup_at([0.0, 0.75], "clamp"), t[0, 0], atol=1e-15)
    np.testing.assert_allclose(_lookup_at([-1.0, 2.0], "clamp"), t[0, 0], atol=1e-15)
    # Past u = 1 (a face across a seam) repeats the texture.
    np.testing.assert_allclose(_lookup_at([1 + 0.5 / 3, 0.75]), t[0, 0], atol=1e-15)
    # The coordinates are interpolated from the corners with the barycentrics.
    corners = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
    albedo = dp.Albedo.texture(TEXTURE, corners)
    got = evaluate(albedo, jnp.zeros((1, 3), jnp.int32), jnp.zeros(1, jnp.int32), jnp.asarray([[0.5], [0.5 / 3], [0.25]]))
    np.testing.assert_allclose(np.asarray(got)[:, 0], _lookup_at([0.5 / 3, 0.25]), atol=1e-15)


def _reference_albedo(albedo: dp.Albedo, faces, face, bary, shading) -> np.ndarray:
    """`rd` `(P, 3)` where the model of `shading` reads it, written plainly from the definitions."""
    kind = albedo.kind
    values = np.asarray(albedo.values)
    if kind == "parts":
        return values[np.asarray(albedo.labels)[face]]
    if kind == "vertices":
        b = np.full_like(bary, 1 / 3) if shading == "flat" else bary
        return np.einsum("pk,pkc->pc", b, values[faces[face]])
    out = np.zeros((len(face), 3))
    ht, wt = albedo.shape
    for p, (f, b) in enumerate(zip(face, bary)):
        u, v = b @ np.asarray(albedo.uv)[f]
        x, y = u * wt - 0.5, (1 - v) * ht - 0.5
        for i in (int(np.floor(y)), int(np.floor(y)) + 1):
            for j in (int(np.floor(x)), int(np.floor(x)) + 1):
                weight = (1 - abs(y - i)) * (1 - abs(x - j))
                out[p] += weight * values.reshape(ht, wt, 3)[i % ht, j % wt]
    return out


@pytest.mark.parametrize("shading", ["flat", "gouraud", "phong"])
def test_albedo_maps_shade_as_the_model_says(shading):
    """Parts and textures in every mode (and per-vertex colours in flat and Phong) against the model
    per pixel, I = Ia ra(x) + rd(x) D + rs S, with D and S from uniform renders (the image is linear
    in rd): the light is interpolated as before and multiplied by the albedo where it is read."""
    scene = _sphere_scene()
    mesh, opts = scene.mesh, dp.RenderOptions(shading=shading)
    faces, v = np.asarray(mesh.faces), np.asarray(mesh.vertices)
    rng = np.random.default_rng(0)
    one, zero, ambient_only = (dp.render(scene, dp.Material(RA, rd, rs, H), opts) for rd, rs in ((1.0, RS), (0.0, RS), (0.0, 0.0)))
    light, rest = np.asarray(one - zero), np.asarray(zero)
    fragments = dp.rasterize(scene)
    covered = np.asarray(fragments.mask).reshape(-1)
    face = np.asarray(fragments.face_id).reshape(-1)[covered]
    bary = np.asarray(fragments.bary).reshape(-1, 3)[covered]
    texture = rng.uniform(0.1, 0.9, (8, 16, 3))
    maps = [dp.Albedo.parts((v[faces].mean(1)[:, 0] > 0).astype(int), [[0.8, 0.2, 0.1], [0.1, 0.3, 0.7]]),
            dp.Albedo.texture(texture, dp.spherical_uv(v, faces)),
            dp.Albedo.texture(texture, dp.spherical_uv(v, faces), ambient=True)]
    if shading != "gouraud":  # Gouraud lights vertex colours at the vertices: the next test
        maps.append(dp.Albedo.vertices(rng.uniform(0.1, 0.9, (len(v), 3))))
    for albedo in maps:
        got = np.asarray(dp.render(scene, dp.Material(RA, albedo, RS, H), opts)).reshape(-1, 3)
        rd = _reference_albedo(albedo, faces, face, bary, shading)
        expected = light.reshape(-1, 3)[covered] * rd + rest.reshape(-1, 3)[covered]
        if albedo.ambient:  # ra(x) = ra rd(x): the ambient term is scaled by rd too
            ambient = np.asarray(ambient_only).reshape(-1, 3)[covered]
            expected += ambient * (rd - 1)
        np.testing.assert_allclose(got[covered], expected, atol=1e-12, err_msg=f"{shading} {albedo.kind}")
        assert np.all(got[~covered] == 0)
        if shading == "phong":  # shade from the fragments: the same image
            shaded = dp.shade(fragments, scene, dp.Material(RA, albedo, RS, H), opts)
            np.testing.assert_allclose(np.asarray(shaded).reshape(-1, 3), got, atol=1e-12)


def test_vertex_colours_under_gouraud_are_lit_at_the_vertices():
    """The seed's Gouraud rule with a colour per vertex: each vertex's intensity from the Phong formula
    with its own rd, written out by hand, then interpolated along edges and scanlines."""
    corners = np.array([[-1.0, -1.0, 0.0], [1.5, -0.8, 0.0], [-0.6, 1.4, 0.0]])
    mesh = dp.Mesh(corners, np.array([[0, 1, 2]]))
    eye, light, intensity = np.array([0.2, 0.1, 3.0]), np.array([1.0, 0.5, 2.0]), np.array([0.9, 0.8, 0.7])
    camera = dp.Camera.look_at(eye=eye, target=(0, 0, 0), fov_y=60, width=24, height=24)
    scene = dp.Scene(mesh, camera, dp.PointLights(light[None], intensity[None]), 0.1)
    colours = np.array([[0.9, 0.1, 0.1], [0.1, 0.8, 0.2], [0.2, 0.3, 0.9]])
    n = np.array([0.0, 0.0, 1.0])
    by_hand = []
    for p, rd in zip(corners, colours):
        to_light = (light - p) / np.linalg.norm(light - p)
        e = (eye - p) / np.linalg.norm(eye - p)
        r = 2 * np.dot(n, to_light) * n - to_light
        by_hand.append(0.1 * RA + intensity * (rd * max(np.dot(n, to_light), 0) + RS * max(np.dot(r, e), 0) ** H))
    opts = dp.RenderOptions(shading="gouraud", interpolation="screen")
    got = dp.render(scene, dp.Material(RA, dp.Albedo.vertices(colours), RS, H), opts)
    fragments = dp.rasterize(scene)
    expected = dp.interpolate(jnp.asarray(np.array(by_hand)), fragments, mesh.faces, "screen")
    assert int(fragments.mask.sum()) > 100
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-12)


def test_texel_gradients_match_finite_differences():
    scene = _sphere_scene(16)
    v, f = np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces)
    albedo = dp.Albedo.texture(np.random.default_rng(1).uniform(0.2, 0.8, (4, 8, 3)), dp.spherical_uv(v, f), ambient=True)
    weights = jnp.asarray(np.random.default_rng(2).normal(size=(16, 16, 3)))

    def loss(values, ra):
        image = dp.render(scene, dp.Material(ra, albedo.with_values(values), RS, H))
        return jnp.sum(weights * image**2)

    check_grads(loss, (albedo.values, jnp.asarray(RA)), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)
    # Exactly the texels some pixel reads get a gradient.
    g = np.asarray(jax.grad(loss)(albedo.values, RA))
    np.testing.assert_array_equal(np.abs(g).sum(1) > 0, _read(albedo, scene))


def test_spherical_uv_by_hand():
    # u = atan2(x, z) / 2 pi + 0.5: the seam (u = 0 = 1) is the half-plane x = 0, z < 0.
    v = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1e-9, 0.0, -1.0], [-1e-9, 0.0, -1.0],
                  [0.5, 0.0, -1.0]])
    uv = dp.spherical_uv(v, np.array([[0, 1, 2], [3, 4, 5]]), centre=(0, 0, 0))
    np.testing.assert_allclose(uv[0], [[0.5, 0.5], [0.75, 0.5], [0.625, 1.0]], atol=1e-12)  # the pole: its neighbours' mean
    # The face across the seam (u near 0 and near 1) is moved past 1, not stretched over the texture.
    assert np.ptp(uv[1, :, 0]) < 0.5 and uv[1, :, 0].max() > 1
    sphere = dp.load_scene(dp.DEFAULT_SCENE).scene.mesh
    uv = dp.spherical_uv(sphere.vertices, sphere.faces)
    assert np.ptp(uv[..., 0], axis=1).max() < 0.5


def test_bad_albedo_is_refused():
    with pytest.raises(dp.MaterialError, match=r"labels must lie in \[0, 2\).*face 1 has label 5"):
        dp.Albedo.parts([0, 5], [[1, 0, 0], [0, 1, 0]])
    with pytest.raises(dp.MaterialError, match="must have shape \\(K, 3\\)"):
        dp.Albedo.vertices(np.ones((4, 2)))
    with pytest.raises(dp.MaterialError, match="finite and >= 0"):
        dp.Albedo.vertices([[0.1, -0.2, 0.3]])
    with pytest.raises(dp.MaterialError, match="texture image must have shape"):
        dp.Albedo.texture(np.ones((4, 4, 4)), np.zeros((1, 3, 2)))
    with pytest.raises(dp.MaterialError, match="needs the mesh's faces"):
        dp.Albedo.texture(np.ones((4, 4, 3)), np.zeros((5, 2)))
    with pytest.raises(dp.MaterialError, match="do not belong to this mesh"):
        dp.Albedo.texture(np.ones((4, 4, 3)), np.zeros((5, 2)), [[0, 1, 7]])
    with pytest.raises(dp.MaterialError, match="uv must be finite"):
        dp.Albedo.texture(np.ones((4, 4, 3)), np.full((1, 3, 2), np.nan))
    with pytest.raises(dp.OptionError, match="unknown texture wrap 'mirror'"):
        dp.Albedo.texture(np.ones((4, 4, 3)), np.zeros((1, 3, 2)), wrap="mirror")
    scene = _sphere_scene(8)
    with pytest.raises(dp.MaterialError, match="1 uv rows for a mesh of 1280 faces"):
        dp.render(scene, dp.Material(RA, dp.Albedo.texture(np.ones((2, 2, 3)), np.zeros((1, 3, 2))), RS, H))
    with pytest.raises(dp.MaterialError, match="3 colours for a mesh of 642 vertices"):
        dp.render(scene, dp.Material(RA, dp.Albedo.vertices(np.ones((3, 3))), RS, H))
    mapped = dp.Material(RA, dp.Albedo.vertices(np.ones((642, 3))), RS, H)
    with pytest.raises(dp.MaterialError, match="illuminate takes a uniform material"):
        dp.illuminate(jnp.zeros((1, 3)), jnp.asarray([[0.0, 0.0, 1.0]]), jnp.asarray([[0.0, 0.0, 1.0]]), scene, mapped)
    with pytest.raises(fitting.FitError, match="init takes a uniform material"):
        fitting.fit(np.full((8, 8, 3), 0.3), scene, init=mapped, model="rgb")
    with pytest.raises(dp.MaterialError, match="holds integers"):
        dp.Albedo.texture(np.ones((4, 4, 3), np.uint8), np.zeros((1, 3, 2)))


# ---- fitting an albedo map (fitting._albedo) ----

RA_TRUE, RS_TRUE, H_TRUE = 0.2, 0.5, 30.0


def _maps(scene):
    v, f = np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces)
    rng = np.random.default_rng(0)
    return {"parts": dp.Albedo.parts((v[f].mean(1)[:, 0] > 0).astype(int), [[0.8, 0.2, 0.1], [0.1, 0.3, 0.7]]),
            "vertices": dp.Albedo.vertices(rng.uniform(0.1, 0.9, (len(v), 3))),
            "texture": dp.Albedo.texture(rng.uniform(0.1, 0.9, (8, 16, 3)), dp.spherical_uv(v, f))}


def _read(albedo, scene) -> np.ndarray:
    """Which values some covered pixel reads with a non-zero weight `(K,)` (a superset of what counts: rim
    pixels may be left out), from the definition: parts by the face's label, vertex colours by the face's
    corners, texels by the four texel centres around the pixel's interpolated coordinates."""
    fragments = dp.rasterize(scene)
    covered = np.asarray(fragments.mask).reshape(-1)
    face = np.asarray(fragments.face_id).reshape(-1)[covered]
    out = np.zeros(albedo.size, bool)
    if albedo.kind == "parts":
        out[np.asarray(albedo.labels)[face]] = True
    elif albedo.kind == "vertices":
        out[np.asarray(scene.mesh.faces)[face].ravel()] = True
    else:
        ht, wt = albedo.shape
        bary = np.asarray(fragments.bary).reshape(-1, 3)[covered]
        u, v = np.einsum("pk,pkc->cp", bary, np.asarray(albedo.uv)[face])
        x, y = u * wt - 0.5, (1 - v) * ht - 0.5
        for dy in (0, 1):
            for dx in (0, 1):
                weight = (1 - np.abs(y - (np.floor(y) + dy))) * (1 - np.abs(x - (np.floor(x) + dx)))
                i, j = (np.floor(y).astype(int) + dy) % ht, (np.floor(x).astype(int) + dx) % wt
                out[(i * wt + j)[weight > 0]] = True
    return out


@pytest.mark.parametrize("kind, shading", [("parts", "flat"), ("vertices", "phong"), ("texture", "gouraud")])
def test_albedo_fit_recovers_each_kind(kind, shading):
    """Noise-free: ra, rs, h to 1e-8; each determined value within 3 of its standard errors and most to 1e-9;
    the values no covered pixel reads reported as not determined (NaN), never as fitted values."""
    scene = _sphere_scene(48)
    albedo = _maps(scene)[kind]
    target = dp.render(scene, dp.Material(RA_TRUE, albedo, RS_TRUE, H_TRUE), shading=shading)
    template = albedo.with_values(np.full((albedo.size, 3), 0.5))
    result = fitting.fit(np.asarray(target), scene, shading=shading, specular="phong", albedo=template)
    assert result.success, result.message
    for name, truth in (("ra_r", RA_TRUE), ("rs_g", RS_TRUE), ("h", H_TRUE)):
        assert abs(result.params[name] - truth) <= 1e-8 * truth, (name, result.params[name])
    determined = result.albedo_determined
    values, se = np.asarray(result.albedo.values), result.albedo_stderr
    error = np.abs(values - np.asarray(albedo.values))[determined]
    assert np.all(error <= 3 * se[determined])
    assert np.median(error) <= 1e-9
    assert not np.any(determined & ~_read(albedo, scene))
    assert np.all(np.isnan(values[~determined])) and np.all(np.isnan(se[~determined]))
    assert result.options["determined"] == determined.sum() >= {"parts": 2, "vertices": 100, "texture": 40}[kind]
    summary = json.loads(result.to_json())  # the JSON summarises the map; the arrays stay on the result
    assert summary["albedo"] == {"kind": kind, "values": albedo.size}
    assert summary["albedo_determined"] == determined.sum()
    assert summary["albedo_stderr"] == pytest.approx(float(np.median(se[determined])))


@pytest.mark.parametrize("kind", ["parts", "texture"])
def test_an_albedo_map_is_fitted_under_cast_shadows(kind):
    """A sphere on a plane (`benchmarks lights`' scene), the sphere's shadow on the plane, its colours a map:
    with `shadows=True` the map's fit is exact (ra, rs, h to 1e-8; the determined values within 3 of their
    standard errors, most to 1e-9, as without shadows); with `shadows=False` the shadow is not explained,
    and the fit says so."""
    from benchmarks.lights import SHADOW_LIGHTS, _shadow_scene

    scene = _shadow_scene(48, SHADOW_LIGHTS)
    v, f = np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces)
    on_plane = v[f].mean(1)[:, 1] <= v[:, 1].min() + 1e-9
    if kind == "parts":
        albedo = dp.Albedo.parts(on_plane.astype(int), [[0.8, 0.3, 0.2], [0.3, 0.5, 0.6]])
    else:
        albedo = dp.Albedo.texture(np.random.default_rng(5).uniform(0.2, 0.8, (6, 12, 3)), dp.spherical_uv(v, f))
    target = np.asarray(dp.render(scene, dp.Material(RA_TRUE, albedo, RS_TRUE, H_TRUE), shading="phong", shadows=True))
    template = albedo.with_values(np.full((albedo.size, 3), 0.5))
    shadowed = fitting.fit(target, scene, shading="phong", specular="phong", albedo=template, shadows=True)
    assert shadowed.success and shadowed.options["shadows"] is True, shadowed.message
    for name, truth in (("ra_r", RA_TRUE), ("rs_g", RS_TRUE), ("h", H_TRUE)):
        assert abs(shadowed.params[name] - truth) <= 1e-8 * truth, (name, shadowed.params[name])
    determined = shadowed.albedo_determined
    assert determined.sum() >= {"parts": 2, "texture": 30}[kind]
    error = np.abs(np.asarray(shadowed.albedo.values) - np.asarray(albedo.values))[determined]
    assert np.all(error <= 3 * shadowed.albedo_stderr[determined]) and np.median(error) <= 1e-9, np.median(error)
    plain = fitting.fit(target, scene, shading="phong", specular="phong", albedo=template, shadows=False)
    assert not plain.success and plain.explained is False, plain.message


def test_gouraud_vertex_colours_take_the_highlights_place():
    """Gouraud lights per-vertex colours at the vertices, as it does the highlight: the colours can absorb
    rs S at each vertex, so rs and h are reported not identifiable and the fit does not succeed (two-sided:
    the back faces' corners lit with the flipped normals)."""
    scene = _sphere_scene(48)
    albedo = _maps(scene)["vertices"]
    target = dp.render(scene, dp.Material(RA_TRUE, albedo, RS_TRUE, H_TRUE), shading="gouraud", two_sided=True)
    result = fitting.fit(np.asarray(target), scene, shading="gouraud", specular="phong", two_sided=True, albedo=albedo)
    assert not result.success and "rs_r, rs_g, rs_b not identifiable beside the albedo map" in result.message
    assert not result.identifiable["h"] and result.stderr["rs_r"] == np.inf


def test_a_scene_without_ambient_light_leaves_ra_out():
    scene = _sphere_scene(48)
    scene = dp.Scene(scene.mesh, scene.camera, scene.lights, 0.0)
    albedo = _maps(scene)["parts"]
    target = dp.render(scene, dp.Material(RA_TRUE, albedo, RS_TRUE, H_TRUE), shading="flat")
    result = fitting.fit(np.asarray(target), scene, shading="flat", specular="phong", albedo=albedo)
    assert result.success, result.message
    assert result.reasons["ra_g"].startswith("no ambient light") and result.stderr["ra_g"] == np.inf
    assert abs(result.params["h"] - H_TRUE) <= 1e-8 * H_TRUE
    np.testing.assert_allclose(np.asarray(result.albedo.values), np.asarray(albedo.values), rtol=1e-9)


def test_probed_standard_errors_agree_with_the_dense_diagonal(monkeypatch):
    from fitting import _albedo

    scene = _sphere_scene(48)
    v, f = np.asarray(scene.mesh.vertices), np.asarray(scene.mesh.faces)
    # The spherical seam turned to face the camera (the texture repeats), so that pixels read across it.
    albedo = dp.Albedo.texture(np.random.default_rng(3).uniform(0.1, 0.9, (24, 48, 3)), dp.spherical_uv(v, f) + [0.5, 0])
    target = np.asarray(dp.render(scene, dp.Material(RA_TRUE, albedo, RS_TRUE, H_TRUE)))
    dense = fitting.fit(target, scene, shading="phong", specular="phong", albedo=albedo)
    colours = []
    monkeypatch.setattr(_albedo, "DENSE_LIMIT", 0)
    monkeypatch.setattr(_albedo, "_colours", lambda *a, f=_albedo._colours: colours.append(f(*a)) or colours[-1])
    probed = fitting.fit(target, scene, shading="phong", specular="phong", albedo=albedo)
    both = dense.albedo_determined & probed.albedo_determined
    assert both.sum() >= 0.95 * dense.albedo_determined.sum()
    assert colours and colours[0].max() + 1 < colours[0].size / 4  # (over the values read) shared: probing is exercised
    ratio = probed.albedo_stderr[both] / dense.albedo_stderr[both]
    assert abs(np.median(ratio) - 1) < 1e-2 and np.mean(np.abs(ratio - 1) < 0.1) >= 0.9, np.quantile(ratio, [0, .5, 1])
    for name in ("ra_r", "rs_b", "h"):  # the globals' part is exact in both
        assert probed.stderr[name] == pytest.approx(dense.stderr[name], rel=1e-6)


def test_albedo_intervals_cover_at_one_percent_noise():
    """The determined texels' 95% intervals (h marginalised, the prior weighed by the residuals) hold the truth
    in 93-97% of cases: 20 noisy targets, about 1,100 values (measured 0.945 over 40 targets here)."""
    scene = _sphere_scene(48)
    albedo = _maps(scene)["texture"]
    clean = np.asarray(dp.render(scene, dp.Material(RA_TRUE, albedo, RS_TRUE, H_TRUE)))
    inside = total = 0
    for seed in range(20):
        target = clean + np.random.default_rng(seed).normal(0, 0.01 * clean.max(), clean.shape)
        result = fitting.fit(target, scene, shading="phong", specular="phong", albedo=albedo)
        assert result.success, result.message
        d = result.albedo_determined
        error = np.abs(np.asarray(result.albedo.values) - np.asarray(albedo.values))[d]
        inside, total = inside + np.sum(error <= 1.96 * result.albedo_stderr[d]), total + error.size
    assert total > 1000 and 0.93 <= inside / total <= 0.97, (inside / total, total)


def test_albedo_fit_refuses_what_it_does_not_do():
    scene = _sphere_scene(8)
    target = np.full((8, 8, 3), 0.3)
    tex = _maps(scene)["texture"]
    cases = [(dict(albedo="texture"), "albedo must be a diffphong.Albedo"),
             (dict(albedo=dp.Albedo.texture(np.ones((2, 2, 3)), np.asarray(tex.uv), ambient=True)), "ambient tied"),
             (dict(albedo=tex, shadows="auto"), "known shadows: shadows=True or False, not 'auto'"),
             (dict(albedo=tex, init=dp.Material(0.1, 0.5)), "init and starts are not taken"),
             (dict(albedo=tex, shading="auto"), "known shading"),
             (dict(albedo=tex, free=("lights.position",)), "free and priors are not taken"),
             (dict(albedo=tex, model="rgb"), "model='rgb' is not taken"),
             (dict(albedo=dp.Albedo.vertices(np.ones((3, 3)))), "3 colours for a mesh of 642 vertices")]
    for keywords, message in cases:
        keywords = {"shading": "phong", "specular": "phong", **keywords}
        with pytest.raises(dp.DiffPhongError, match=message):
            fitting.fit(target, scene, **keywords)


def test_load_uv_reads_an_objs_corners_in_load_meshs_face_order(tmp_path):
    # Two quads sharing an edge whose vertices take other coordinates in each (a seam), one with relative indices.
    path = tmp_path / "quads.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nv 2 1 0\n"
                    "vt 0 0\nvt 0.5 0\nvt 0.5 1\nvt 0 1\nvt 0.6 0\nvt 1 0\nvt 1 1\nvt 0.6 1\n"
                    "f 1/1 2/2 3/3 4/4\nf -5/-4 -2/-3 -1/-2 -4/-1\n")
    mesh = dp.load_mesh(path)
    uv = dp.load_uv(path, mesh)
    vt = np.array([[0, 0], [0.5, 0], [0.5, 1], [0, 1], [0.6, 0], [1, 0], [1, 1], [0.6, 1]], float)
    position = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [1, 0, 0], [2, 0, 0], [2, 1, 0], [1, 1, 0]], float)
    # Each of load_mesh's triangles, whatever its order, carries the coordinates of its corners' quad.
    corners = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    for f in range(4):
        quad = 0 if np.all(corners[f][:, 0] <= 1) and not np.all(corners[f][:, 0] == 1) else 1
        for c in range(3):
            at = np.flatnonzero(np.all(position[4 * quad: 4 * quad + 4] == corners[f, c], axis=1))[0] + 4 * quad
            np.testing.assert_array_equal(uv[f, c], vt[at])
    other = tmp_path / "other.obj"
    other.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n")
    with pytest.raises(dp.MeshError, match="do not belong to this mesh"):
        dp.load_uv(other, mesh)
    bare = tmp_path / "bare.obj"
    bare.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(dp.MeshError, match="has no texture coordinates"):
        dp.load_uv(bare)
    with pytest.raises(dp.MeshError, match="no such file"):
        dp.load_uv(tmp_path / "mesh.ply")


def _textured_scene_file(folder, albedo_table: str) -> "pathlib.Path":
    """The default scene at 48² (as `_sphere_scene(48)`: its fits share programs) with `albedo_table` as its
    `[material.albedo]`."""
    text = dp.DEFAULT_SCENE.read_text().replace('path = "sphere.obj"', f'path = "{dp.DEFAULT_SCENE.parent / "sphere.obj"}"')
    text = text.replace("eye = [0.0, 0.8, 3.2]", "eye = [0.3, 0.8, 3.2]").replace("width = 256", "width = 48")
    text = text.replace("height = 256", "height = 48").replace("rd = [0.7, 0.45, 0.3]\n", "")
    path = folder / "scene.toml"
    path.write_text(text + "\n[material.albedo]\n" + albedo_table)
    return path


def test_scene_file_texture_renders_and_the_cli_writes_the_fitted_map(tmp_path, capsys):
    from diffphong._cli import main

    texture = np.random.default_rng(1).uniform(0.1, 0.9, (8, 16, 3)).astype(np.float32)
    dp.write_image(tmp_path / "texture.exr", texture)
    path = _textured_scene_file(tmp_path, 'texture = "texture.exr"\nuv = "spherical"\nwrap = "clamp"\n')
    loaded = dp.load_scene(path)
    mesh = loaded.scene.mesh
    albedo = loaded.material.rd
    assert albedo.kind == "texture" and albedo.wrap == "clamp" and albedo.shape == (8, 16)
    assert loaded.texture_path == tmp_path / "texture.exr"
    np.testing.assert_array_equal(np.asarray(albedo.values), texture.reshape(-1, 3))
    np.testing.assert_array_equal(np.asarray(albedo.uv), dp.spherical_uv(mesh.vertices, mesh.faces))
    (tmp_path / "out").mkdir()  # written back elsewhere, the file still names the same texture
    again = dp.load_scene(dp.save_scene(tmp_path / "out" / "copy.toml", loaded, loaded.scene))
    assert again.texture_path.resolve() == (tmp_path / "texture.exr").resolve() and again.material.rd.wrap == "clamp"
    np.testing.assert_array_equal(np.asarray(again.material.rd.values), texture.reshape(-1, 3))
    # The command line renders it as the library does, and fits it back.
    assert main(["render", str(path), "-o", str(tmp_path / "target.exr")]) == 0
    target = dp.read_image(tmp_path / "target.exr")
    np.testing.assert_allclose(target, dp.render(loaded.scene, loaded.material, loaded.options), atol=1e-6)
    out = tmp_path / "fitted.exr"
    code = main(["fit", str(tmp_path / "target.exr"), "--scene", str(path), "--albedo", "texture",
                 "--albedo-out", str(out), "--json", str(tmp_path / "fit.json")])
    text = capsys.readouterr().out
    assert code == 0, text
    values, se, mask = (dp.read_image(tmp_path / f"fitted{part}.exr") for part in ("", "-stderr", "-mask"))
    summary = json.loads((tmp_path / "fit.json").read_text())
    determined = mask[..., 0] == 1
    assert np.all((mask == 0) | (mask == 1)) and determined.sum() == summary["albedo_determined"] >= 40
    assert f"albedo (texture): {determined.sum()} of 128 values determined" in text
    assert np.all(values[~determined] == 0) and np.all(se[~determined] == 0) and np.all(se[determined] > 0)
    # The float32 target's rounding (6e-8 of its peak) is all that separates the texels from the truth.
    error = np.abs(values - texture)[determined]
    # Measured: median 0, the largest error 0.45 of its standard error (floored at 1e-4 of the peak).
    assert np.median(error) <= 1e-7 and np.all(error <= se[determined]), (np.median(error), np.max(error / se[determined]))
    assert summary["params"]["h"] == pytest.approx(35.0, rel=1e-5)
    # As .npz: the same map with NaN where a texel is not determined.
    assert main(["fit", str(tmp_path / "target.exr"), "--scene", str(path), "--albedo", "texture",
                 "--albedo-out", str(tmp_path / "fitted.npz")]) == 0
    stored = np.load(tmp_path / "fitted.npz")
    np.testing.assert_array_equal(stored["determined"], determined.reshape(-1))
    np.testing.assert_allclose(stored["values"][stored["determined"]], values[determined], rtol=1e-6)
    assert np.all(np.isnan(stored["stderr"][~stored["determined"]]))
    # Without a texture in the scene file: a gray one of --albedo-size over --uv. The prior's centre moves, and
    # with it the borderline texels (2 of 128 here); the texels both determine agree within their errors.
    plain = tmp_path / "plain.toml"
    plain.write_text(path.read_text().split("[material.albedo]")[0].replace("[material]\n", "[material]\nrd = 0.5\n"))
    assert main(["fit", str(tmp_path / "target.exr"), "--scene", str(plain), "--albedo", "texture", "--uv", "spherical",
                 "--albedo-size", "16x8", "--albedo-out", str(tmp_path / "gray.npz")]) == 0
    gray = np.load(tmp_path / "gray.npz")
    both = gray["determined"] & stored["determined"]
    assert np.sum(gray["determined"] != stored["determined"]) <= 3 and both.sum() >= 40
    shift = np.abs(gray["values"][both] - stored["values"][both]) / stored["stderr"][both]
    assert shift.max() <= 0.03 and np.median(shift) <= 1e-6, (shift.max(), np.median(shift))  # 0.012 and 2e-7 of an SE
    capsys.readouterr()
    assert main(["fit", str(tmp_path / "target.exr"), "--scene", str(plain), "--albedo", "texture"]) == 2
    assert "--uv spherical projects the mesh instead" in capsys.readouterr().err  # sphere.obj has no coordinates
    # Nothing the user owns is overwritten; --albedo-out needs a map; a vertex map is no image.
    before = (tmp_path / "fitted-mask.exr").read_bytes()
    assert main(["fit", str(tmp_path / "target.exr"), "--scene", str(path), "--albedo", "texture",
                 "--albedo-out", str(out)]) == 2
    assert "fitted" in capsys.readouterr().err and (tmp_path / "fitted-mask.exr").read_bytes() == before
    for flags, message in ((["--albedo-out", str(tmp_path / "a.exr")], "give --albedo parts, vertices, texture or auto"),
                           (["--albedo", "vertices", "--albedo-out", str(tmp_path / "a.exr")], "give a .npz path"),
                           (["--albedo", "texture", "--albedo-out", str(tmp_path / "a.png")], "are float files"),
                           (["--albedo", "texture", "--scene-out", str(tmp_path / "s.toml")], "give --albedo-out an image")):
        assert main(["fit", str(tmp_path / "target.exr"), "--scene", str(path), *flags]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "a.exr").exists() and not (tmp_path / "s.toml").exists()
    # --scene-out beside --albedo-out: a scene file naming the fitted texture, which reads back as fitted.
    assert main(["fit", str(tmp_path / "target.exr"), "--scene", str(path), "--albedo", "texture", "--albedo-out",
                 str(tmp_path / "out" / "map.exr"), "--scene-out", str(tmp_path / "fitted.toml")]) == 0
    back = dp.load_scene(tmp_path / "fitted.toml")
    assert back.texture_path.resolve() == (tmp_path / "out" / "map.exr").resolve() and back.material.rd.wrap == "clamp"
    np.testing.assert_array_equal(np.asarray(back.material.rd.values), values.reshape(-1, 3))
    np.testing.assert_array_equal(np.asarray(back.material.rd.uv), np.asarray(albedo.uv))  # uv = "spherical", kept
    assert float(back.material.h) == pytest.approx(summary["params"]["h"], rel=1e-12)


def test_scene_file_albedo_errors_name_the_key(tmp_path):
    dp.write_image(tmp_path / "texture.png", np.full((4, 4, 3), 0.5))
    cases = [('texture = "texture.png"\n', 'uv = "spherical" projects'),  # sphere.obj has no coordinates
             ('texture = "missing.png"\nuv = "spherical"\n', "material.albedo.texture: .*missing.png"),
             ('texture = "texture.png"\nuv = "cube"\n', "material.albedo.uv"),
             ('texture = "texture.png"\nuv = "spherical"\nshine = 1\n', "unknown key material.albedo.shine"),
             ('uv = "spherical"\n', "missing required key material.albedo.texture")]
    for table, message in cases:
        with pytest.raises(dp.SceneFileError, match=message):
            dp.load_scene(_textured_scene_file(tmp_path, table))
    both = _textured_scene_file(tmp_path, 'texture = "texture.png"\nuv = "spherical"\n')
    both.write_text(both.read_text().replace("[material]\n", "[material]\nrd = 0.5\n"))
    with pytest.raises(dp.SceneFileError, match="material.rd and \\[material.albedo\\] are both given"):
        dp.load_scene(both)


def test_the_albedo_ladder_climbs_only_as_far_as_the_target_needs():
    """At 1% noise, uniform, two-part and textured targets: the ladder [parts, texture] stops at the rung that
    made each (20 of 20 seeds each in `python -m benchmarks albedo`; 4 here), and lists the rungs it fitted."""
    scene = _sphere_scene(48)
    maps = _maps(scene)
    ladder = [maps["parts"].with_values(np.full((2, 3), 0.5)), maps["texture"].with_values(np.full((128, 3), 0.5))]
    cases = {"uniform": (np.array([0.5, 0.4, 0.3]), 1), "parts": (maps["parts"], 2), "texture": (maps["texture"], 3)}
    for name, (rd, rungs) in cases.items():
        clean = np.asarray(dp.render(scene, dp.Material(RA_TRUE, rd, RS_TRUE, H_TRUE)))
        for seed in range(4):
            target = clean + np.random.default_rng(seed).normal(0, 0.01 * clean.max(), clean.shape)
            # One uniform model (the default, "auto", compiles its whole ladder: the benchmark runs it).
            result = fitting.fit(target, scene, shading="phong", specular="phong", model="rgb", albedo=ladder)
            assert result.success, (name, seed, result.message)
            assert len(result.candidates) == rungs and result.candidates[-1]["chosen"], (name, seed, result.candidates)
            assert [c["success"] for c in result.candidates] == [False] * (rungs - 1) + [True]
            assert (result.albedo.kind if result.albedo is not None else "uniform") == name
            assert result.options["albedo_path"].startswith("uniform: rgb")
    with pytest.raises(dp.DiffPhongError, match="list of diffphong.Albedo templates"):
        fitting.fit(clean, scene, shading="phong", specular="phong", albedo=[])
    with pytest.raises(dp.DiffPhongError, match="known shading"):
        fitting.fit(clean, scene, shading="auto", specular="phong", albedo=ladder)
    for keywords, message in ((dict(loss="huber"), "not loss='huber'"), (dict(starts=3), "init and starts are not taken"),
                              (dict(shadows="auto"), "known shadows")):  # refused before the uniform rung runs
        with pytest.raises(dp.DiffPhongError, match=message):
            fitting.fit(clean, scene, shading="phong", specular="phong", albedo=ladder, **keywords)


def test_recentred_variance_matches_the_dense_formula():
    """ra's and rs's variance after m recentrings, `e^T M A M^T e` with `M = sum_{i<=m} (N^-1 R)^i N^-1`, against
    dense matrices built from the same rows (a small random problem: 40 values, 300 pixels, 3 reads each)."""
    from fitting import _albedo

    rng = np.random.default_rng(5)
    size, pixels = 40, 300
    rows = dict(k=rng.integers(0, size, (3, pixels)), g=rng.uniform(0.1, 1, (3, 3, pixels)),
                ambient=rng.uniform(0.5, 1, (3, pixels)), w=rng.uniform(0.5, 2, (3, pixels)), y=rng.uniform(0, 1, (3, pixels)),
                coef=rng.uniform(0, 1, (1, 3, pixels)), log=np.log(rng.uniform(0.3, 1, (1, pixels))))
    ridge = np.full((size, 3), 0.7)
    blocks = _albedo.Blocks(rows, size, ridge, np.full((size, 3), 0.5))
    state = blocks.at(12.0)
    for c in range(3):
        jac = np.zeros((pixels, size + 2))
        jac[:, 0] = rows["ambient"][c]
        for j in range(3):
            np.add.at(jac, (np.arange(pixels), 1 + rows["k"][j]), rows["g"][j, c])
        jac[:, -1] = state["spec"][c]
        a = jac.T @ (rows["w"][c][:, None] * jac)
        r = np.diag(np.r_[0.0, ridge[:, c], 0.0])
        n_inv = np.linalg.inv(a + r)
        for rounds in (0, 1, 3):
            m = sum(np.linalg.matrix_power(n_inv @ r, i) for i in range(rounds + 1)) @ n_inv
            for which, index in ((0, 0), (1, size + 1)):
                expected = (m @ a @ m.T)[index, index]
                got = _albedo._recentred_variance(blocks, state, c, which, rounds)
                assert got == pytest.approx(expected, rel=1e-9), (c, rounds, which)


def test_load_parts_and_the_cli_ladder_stop_at_a_meshs_parts(tmp_path, capsys):
    """An OBJ of the bundled sphere in two usemtl groups: `load_parts` gives each face its group (in load_mesh's
    order; numbered as trimesh orders the parts), and `diffphong fit --albedo auto` of a two-colour target climbs
    from a uniform material to the parts and stops there (the texture rung is not needed)."""
    from diffphong._cli import main

    sphere = dp.load_mesh(dp.DEFAULT_SCENE.parent / "sphere.obj")
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    group = (v[f].mean(1)[:, 0] > 0).astype(int)
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in v.tolist()]
    for g in (0, 1):
        lines += [f"usemtl part{g}"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[group == g].tolist()]
    (tmp_path / "parts.obj").write_text("\n".join(lines) + "\n")
    mesh = dp.load_mesh(tmp_path / "parts.obj")
    labels = dp.load_parts(tmp_path / "parts.obj", mesh)
    centroid_x = np.asarray(mesh.vertices)[np.asarray(mesh.faces)].mean(1)[:, 0]
    right, left = labels[centroid_x > 0], labels[centroid_x <= 0]  # one group each side, as written
    assert np.all(right == right[0]) and np.all(left == left[0]) and {right[0], left[0]} == {0, 1}
    with pytest.raises(dp.MeshError, match="parts do not belong to this mesh"):
        dp.load_parts(tmp_path / "parts.obj", sphere.normalized())
    path = _textured_scene_file(tmp_path, "")
    text = path.read_text().split("[material.albedo]")[0].replace("[material]\n", "[material]\nrd = 0.5\n")
    path.write_text(text.replace(str(dp.DEFAULT_SCENE.parent / "sphere.obj"), str(tmp_path / "parts.obj")))
    loaded = dp.load_scene(path)
    truth = dp.Albedo.parts(labels, [[0.8, 0.2, 0.1], [0.1, 0.3, 0.7]])
    target = np.asarray(dp.render(loaded.scene, dp.Material(0.25, truth, 0.6, 35.0), loaded.options))
    dp.write_image(tmp_path / "target.exr", target)
    code = main(["fit", str(tmp_path / "target.exr"), "--scene", str(path), "--albedo", "auto", "--model", "rgb",
                 "--albedo-out", str(tmp_path / "parts.npz"), "--json", str(tmp_path / "fit.json")])
    assert code == 0, capsys.readouterr().out
    summary = json.loads((tmp_path / "fit.json").read_text())
    assert [c["label"].split(":")[0].split(" (")[0] for c in summary["candidates"]] == ["uniform", "albedo parts"]
    stored = np.load(tmp_path / "parts.npz")
    np.testing.assert_allclose(stored["values"], np.asarray(truth.values), rtol=1e-5)  # a float32 target
    capsys.readouterr()
    bare = _textured_scene_file(tmp_path, "")
    bare.write_text(bare.read_text().split("[material.albedo]")[0].replace("[material]\n", "[material]\nrd = 0.5\n"))
    for kind, message in (("parts", "has one part"), ("auto", "has one part and no texture coordinates")):
        assert main(["fit", str(tmp_path / "target.exr"), "--scene", str(bare), "--albedo", kind]) == 2
        assert message in capsys.readouterr().err
