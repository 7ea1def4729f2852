"""A peer's physically based render fitted back: Mitsuba 3's `diffuse` BSDF under a `directional`
emitter is our model with rd = rho / pi and a point light far away in the emitter's direction."""

import pathlib

import numpy as np
import pytest
import trimesh

import diffphong as dp
import fitting

mi = pytest.importorskip("mitsuba", reason="mitsuba (the test extra) cannot be imported here")

EYE = (0.6, 1.0, 2.8)
LIGHT = np.array([1.0, 2.5, 3.0]) / np.linalg.norm([1.0, 2.5, 3.0])  # towards the light
RHO, IRRADIANCE, SIZE, SPP = 0.6, 2.0, 64, 256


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
    from benchmarks._mitsuba import write_obj

    write_obj(tmp_path / "ico.obj", mesh)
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
POINT_EYE, POINT_SIZE, POINT_SPP, POINT_SEEDS, POINT_RHO = (0.3, 1.6, 3.6), 64, 8, 16, 0.55
SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "meshes"


def _on_plane(name: str):
    """The icosphere-4 or a shared mesh (normalised), standing on a plane of two triangles."""
    if name == "sphere":
        body = trimesh.creation.icosphere(subdivisions=4)
    else:
        if not (SHARED / f"{name}.obj").exists():
            pytest.skip(f"{SHARED / name}.obj is absent")
        m = dp.load_mesh(SHARED / f"{name}.obj").normalized()
        body = trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.faces), process=False)
    from benchmarks._mitsuba import on_plane

    return on_plane(body)


@pytest.mark.parametrize("name", ["sphere", "spot"])
def test_mitsuba_point_lights_with_shadows(tmp_path, name):
    """Our render with falloff and shadows against Mitsuba's on the pixels away from silhouettes,
    occluding edges and shadow edges, within 3 of Mitsuba's standard errors (its mean and spread over
    seeds); and a Mitsuba target fitted back with default edges recovers rho, the fitter leaving out the
    antialiased silhouettes' and shadow edges' pixels itself."""
    from benchmarks import _mitsuba

    tm = _on_plane(name)
    mesh = dp.Mesh(tm.vertices, tm.faces)
    _mitsuba.write_obj(tmp_path / "scene.obj", mesh)  # our vertex normals: Mitsuba would compute its own
    camera = dict(eye=POINT_EYE, target=(0.0, -0.3, 0.0), fov_y=45.0, size=POINT_SIZE)
    samples = _mitsuba.runs(tmp_path / "scene.obj", camera, POINT_LIGHTS, POINT_RHO, POINT_SPP, POINT_SEEDS)
    cam = dp.Camera.look_at(POINT_EYE, (0.0, -0.3, 0.0), fov_y=45.0, width=POINT_SIZE, height=POINT_SIZE)
    scene = dp.Scene(mesh, cam, dp.PointLights(POINT_LIGHTS[0], POINT_LIGHTS[1], (0.0, 0.0, 1.0)), 0.0)
    stats = _mitsuba.compare(scene, POINT_RHO, samples)
    assert stats["inner"] > 1000 and stats["shadowed"] > 100  # the shadow on the plane is in the comparison
    assert stats["noise"] < 1e-3
    assert stats["within"] >= 0.99
    r = fitting.fit(stats["theirs"], scene, shading="phong", shadows=True, model="diffuse")
    assert r.success, r.message
    assert abs(r.params["rd"] * np.pi / POINT_RHO - 1) < 1e-3
