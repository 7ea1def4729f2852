"""A peer's physically based render fitted back: Mitsuba 3's `diffuse` BSDF under a `directional`
emitter is our model with rd = rho / pi and a point light far away in the emitter's direction."""

import numpy as np
import pytest
import trimesh

import diffphong as dp
import fitting

mi = pytest.importorskip("mitsuba", reason="mitsuba (the test extra) cannot be imported here")

EYE = (0.6, 1.0, 2.8)
LIGHT = np.array([1.0, 2.5, 3.0]) / np.linalg.norm([1.0, 2.5, 3.0])  # towards the light
RHO, IRRADIANCE, SIZE, SPP = 0.6, 2.0, 64, 256


def _write_obj(path, mesh):
    v, n, f = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals), np.asarray(mesh.faces) + 1
    with open(path, "w") as out:
        out.writelines(f"v {a:.17g} {b:.17g} {c:.17g}\n" for a, b, c in v)
        out.writelines(f"vn {a:.17g} {b:.17g} {c:.17g}\n" for a, b, c in n)
        out.writelines(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in f)


def _mitsuba_render(obj, seed=0):
    mi.set_variant("scalar_rgb")
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "fov": 50.0, "fov_axis": "y",
                   "to_world": mi.ScalarTransform4f().look_at(origin=list(EYE), target=[0, 0, 0], up=[0, 1, 0]),
                   "sampler": {"type": "independent", "sample_count": SPP},
                   "film": {"type": "hdrfilm", "width": SIZE, "height": SIZE, "rfilter": {"type": "box"},
                            "pixel_format": "rgb"}},
        "shape": {"type": "obj", "filename": str(obj), "face_normals": False,
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [RHO] * 3}}},
        "light": {"type": "directional", "direction": (-LIGHT).tolist(),
                  "irradiance": {"type": "rgb", "value": [IRRADIANCE] * 3}},
    })
    return np.asarray(mi.render(scene, seed=seed), np.float64)


def test_mitsuba_diffuse_fitted(tmp_path):
    ico = trimesh.creation.icosphere(subdivisions=4)
    mesh = dp.Mesh(ico.vertices, ico.faces)
    _write_obj(tmp_path / "ico.obj", mesh)
    target = _mitsuba_render(tmp_path / "ico.obj")
    cam = dp.Camera.look_at(EYE, (0.0, 0.0, 0.0), fov_y=50.0, width=SIZE, height=SIZE)
    scene = dp.Scene(mesh, cam, dp.PointLights(1e5 * LIGHT[None], IRRADIANCE), 0.0)
    # Default options, no mask: Mitsuba averages each pixel over its area (box filter), so the
    # target bleeds into the background next to its silhouette and the fitter leaves the partial
    # pixels out itself (edges="auto"). Inside, the pixel-area average against our pixel-centre
    # model leaves a smooth residual of a few 1e-4 of the peak, under the default tolerance (1e-3).
    # model="auto" picks "diffuse" too, but compiles the ladder (a minute here): the test names it.
    r = fitting.fit(target, scene, model="diffuse")
    assert r.success, r.message
    # Measured (2026-12-18, seed of _mitsuba_render): 368 edge pixels left out, systematic 2.2e-4,
    # structure 5.9, rd 2.2e-4 below rho / pi.
    assert r.masked_edges > 0 and r.systematic < 5e-4
    # rd's bias is the same pixel-area one, not sampling noise (its spread over seeds is 1e-5):
    # 2.9-3.2e-4 over seeds 0-4 with a hand-eroded mask, 2.2e-4 with the edges the fitter leaves out.
    assert abs(r.params["rd"] / (RHO / np.pi) - 1) < 6e-4
    assert r.params["ra"] < 1e-3 * r.params["rd"]  # no ambient in Mitsuba's scene


# Point emitters with inverse-square falloff and exact shadows (issue 25): Mitsuba's `point` light
# gives radiance rho / pi * I * cos / d^2, ours with attenuation (0, 0, 1), shadows=True, rd = rho / pi.
POINT_LIGHTS = ([[1.2, 3.0, 1.5], [-2.5, 1.8, 1.2]], [6.0, 3.0])
POINT_EYE, POINT_SIZE, POINT_SPP, POINT_SEEDS, POINT_RHO = (0.3, 1.6, 3.6), 64, 12, 24, 0.55


def _sphere_on_plane():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    plane = trimesh.Trimesh([[-3, -1, -3], [3, -1, -3], [3, -1, 3], [-3, -1, 3]], [[0, 2, 1], [0, 3, 2]], process=False)
    return trimesh.util.concatenate([sphere, plane])


def _mitsuba_points(obj, light: int, seed: int):
    """Mitsuba's direct render of one point light alone (its `direct` integrator samples one emitter a
    sample: several lights at once are much noisier than their sum rendered one by one)."""
    mi.set_variant("scalar_rgb")
    position, intensity = POINT_LIGHTS[0][light], POINT_LIGHTS[1][light]
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"},
        "sensor": {"type": "perspective", "fov": 45.0, "fov_axis": "y",
                   "to_world": mi.ScalarTransform4f().look_at(origin=list(POINT_EYE), target=[0, -0.3, 0], up=[0, 1, 0]),
                   "sampler": {"type": "independent", "sample_count": POINT_SPP},
                   "film": {"type": "hdrfilm", "width": POINT_SIZE, "height": POINT_SIZE, "rfilter": {"type": "box"},
                            "pixel_format": "rgb"}},
        "shape": {"type": "obj", "filename": str(obj), "face_normals": False,
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [POINT_RHO] * 3}}},
        "light": {"type": "point", "position": position, "intensity": {"type": "rgb", "value": [intensity] * 3}},
    })
    return np.asarray(mi.render(scene, seed=seed), np.float64)


def test_mitsuba_point_lights_with_shadows(tmp_path):
    """Our render with falloff and shadows against Mitsuba's on the pixels away from silhouettes and
    shadow edges, within 3 of Mitsuba's standard errors (its mean and spread over seeds); and a
    Mitsuba target fitted back recovers rho."""
    tm = _sphere_on_plane()
    mesh = dp.Mesh(tm.vertices, tm.faces)
    _write_obj(tmp_path / "scene.obj", mesh)  # our vertex normals: Mitsuba would compute its own
    runs = np.stack([sum(_mitsuba_points(tmp_path / "scene.obj", i, seed) for i in range(2))
                     for seed in range(POINT_SEEDS)])
    theirs, error = runs.mean(axis=0), runs.std(axis=0, ddof=1) / np.sqrt(POINT_SEEDS)
    camera = dp.Camera.look_at(POINT_EYE, (0.0, -0.3, 0.0), fov_y=45.0, width=POINT_SIZE, height=POINT_SIZE)
    lights = dp.PointLights(POINT_LIGHTS[0], POINT_LIGHTS[1], (0.0, 0.0, 1.0))
    scene = dp.Scene(mesh, camera, lights, 0.0)
    material = dp.Material(0.0, POINT_RHO / np.pi, 0.0, 1.0)
    # our 4x4 point samples a pixel, box-filtered, against Mitsuba's random samples over the pixel
    ours = np.asarray(dp.render(scene, material, shading="phong", shadows=True, samples=4))
    plain = np.asarray(dp.render(scene, material, shading="phong", samples=4))
    face = np.asarray(dp.rasterize(scene).face_id)
    part = np.where(face < 0, -1, np.where(face < len(tm.faces) - 2, 0, 1))  # background, sphere, plane
    marks = [part]  # within 2 pixels of the silhouette, the sphere's edge on the plane, or either light's shadow edge
    for i in range(2):
        one = dp.Scene(mesh, camera, dp.PointLights(POINT_LIGHTS[0][i], POINT_LIGHTS[1][i], (0.0, 0.0, 1.0)), 0.0)
        lit = np.asarray(dp.render(one, material, shading="phong", shadows=True)) > 0
        marks.append(lit[..., 0])
    shadowed = np.any(ours < plain - 1e-9, axis=-1)
    near_edge = np.zeros_like(shadowed)
    for di in range(-2, 3):
        for dj in range(-2, 3):
            for mark in marks:
                near_edge |= np.roll(np.roll(mark, di, 0), dj, 1) != mark
    inner = (face >= 0) & ~near_edge
    assert inner.sum() > 1500 and (shadowed & inner).sum() > 100  # the shadow on the plane is in the comparison
    assert np.median((error / np.maximum(theirs, 1e-9))[inner]) < 1e-2
    within = np.abs(ours - theirs) <= 3 * error + 1e-6
    assert np.mean(np.all(within, axis=-1)[inner]) >= 0.99
    # Fitted back: the fitter leaves out the antialiased silhouette pixels itself (edges="auto"), not yet
    # the pixels a shadow edge crosses (partial too, in an antialiased target): they are masked here.
    shadow_edges = np.zeros_like(shadowed)
    for di in range(-1, 2):
        for dj in range(-1, 2):
            for mark in marks[1:]:
                shadow_edges |= np.roll(np.roll(mark, di, 0), dj, 1) != mark
    r = fitting.fit(theirs, scene, shading="phong", shadows=True, model="diffuse", mask=~shadow_edges)
    assert r.success, r.message
    assert abs(r.params["rd"] * np.pi / POINT_RHO - 1) < 1e-3
