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
