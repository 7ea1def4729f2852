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
    # Mitsuba averages each pixel over its area (box filter): silhouette pixels are partial. Leave
    # them out by a one-pixel erosion of our coverage, until the fitter does so itself.
    covered = np.pad(np.asarray(dp.rasterize(scene).mask), 1)
    inner = np.all([covered[i : i + SIZE, j : j + SIZE] for i in range(3) for j in range(3)], axis=0)
    # tolerance: the pixel-area average against our pixel-centre model leaves a smooth residual of
    # 2-6e-4 of the peak inside (strongest one pixel in from the rim), above the default 1e-4,
    # until the model can be supersampled (issue 23, item 6).
    # Measured (seeds 0-4): systematic 3.5-4.1e-4, structure 11-14. model="auto" picks "diffuse"
    # too, but compiles the ladder (a minute here): the test names the model to stay short.
    r = fitting.fit(target, scene, model="diffuse", mask=inner, tolerance=1e-3)
    assert r.success, r.message
    assert r.systematic < 1e-3
    # Measured: rd 2.9-3.2e-4 below rho / pi (relative) over seeds 0-4: the same pixel-area bias,
    # not sampling noise (its spread over seeds is 1e-5).
    assert abs(r.params["rd"] / (RHO / np.pi) - 1) < 6e-4
    assert r.params["ra"] < 1e-3 * r.params["rd"]  # no ambient in Mitsuba's scene
