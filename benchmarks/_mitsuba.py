"""Mitsuba 3 as a peer for point lights with falloff and cast shadows (issue 25).

Mitsuba's `point` emitter with a `diffuse` BSDF under its `direct` integrator gives radiance
`rho / pi * I * cos / d^2` with exact shadows: ours with `attenuation = (0, 0, 1)`, `shadows=True`,
`rs = 0`, `rd = rho / pi`. Its integrator samples one emitter a sample, so several lights are rendered
one at a time and summed (much less noise than all at once); the mesh is handed over with our vertex
normals (Mitsuba would compute its own). Used by `python -m benchmarks shadows` and
`tests/test_mitsuba.py`.
"""

import pathlib

import numpy as np


def on_plane(body):
    """The trimesh `body` standing on a square plane of two triangles, 6 wide, at its lowest point."""
    import trimesh

    y = float(body.vertices[:, 1].min())
    plane = trimesh.Trimesh([[-3, y, -3], [3, y, -3], [3, y, 3], [-3, y, 3]], [[0, 2, 1], [0, 3, 2]], process=False)
    return trimesh.util.concatenate([body, plane])


def write_obj(path: pathlib.Path, mesh) -> None:
    """`mesh` (a `diffphong.Mesh`) as an OBJ file with our vertex normals."""
    v, n, f = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals), np.asarray(mesh.faces) + 1
    with open(path, "w") as out:
        out.writelines(f"v {a:.17g} {b:.17g} {c:.17g}\n" for a, b, c in v)
        out.writelines(f"vn {a:.17g} {b:.17g} {c:.17g}\n" for a, b, c in n)
        out.writelines(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in f)


def runs(obj: pathlib.Path, camera: dict, lights: tuple, rho: float, spp: int, seeds: int) -> np.ndarray:
    """Mitsuba's `direct` renders `(seeds, H, W, 3)` of the OBJ file, each the sum of the lights rendered one at
    a time at `spp` samples a pixel (box filter). `camera`: `eye`, `target`, `fov_y`, `size`; `lights`:
    `(positions, intensities)` (scalar intensities)."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    out = np.zeros((seeds, camera["size"], camera["size"], 3))
    for position, intensity in zip(*lights):
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "direct"},
            "sensor": {"type": "perspective", "fov": float(camera["fov_y"]), "fov_axis": "y",
                       "to_world": mi.ScalarTransform4f().look_at(origin=list(camera["eye"]),
                                                                  target=list(camera["target"]), up=[0, 1, 0]),
                       "sampler": {"type": "independent", "sample_count": spp},
                       "film": {"type": "hdrfilm", "width": camera["size"], "height": camera["size"],
                                "rfilter": {"type": "box"}, "pixel_format": "rgb"}},
            "shape": {"type": "obj", "filename": str(obj), "face_normals": False,
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [rho] * 3}}},
            "light": {"type": "point", "position": list(position), "intensity": {"type": "rgb", "value": [intensity] * 3}},
        })
        for seed in range(seeds):
            out[seed] += np.asarray(mi.render(scene, seed=seed), np.float64)
    return out


def _near(mark: np.ndarray, radius: int) -> np.ndarray:
    """Pixels with a neighbour within `radius` (a square) of another value of `mark` `(H, W)`."""
    out = np.zeros(mark.shape, bool)
    padded = np.pad(mark, radius, mode="edge")
    h, w = mark.shape
    for di in range(2 * radius + 1):
        for dj in range(2 * radius + 1):
            out |= padded[di : di + h, dj : dj + w] != mark
    return out


def compare(scene, rho: float, samples: np.ndarray, radius: int = 2) -> dict:
    """Ours (Phong shading, shadows, the `(0, 0, 1)` falloff the scene's lights must carry, 4 x 4 samples a
    pixel box-filtered) against Mitsuba's mean over `samples` (`runs`) on the interior pixels: covered, more
    than `radius` pixels from a silhouette or occluding edge (`fitting`'s `partial_pixels`) and from each
    light's shadow edge. **Returns:** the interior and shadowed-interior pixel counts, Mitsuba's median
    relative standard error there, the fraction of interior pixels whose three values lie within 3 standard
    errors (+1e-6) of Mitsuba's mean, and the masks (`edges`: pixels within 1 of a shadow edge)."""
    import diffphong as dp
    from fitting._problem import partial_pixels

    theirs = samples.mean(axis=0)
    error = samples.std(axis=0, ddof=1) / np.sqrt(samples.shape[0])
    material = dp.Material(0.0, rho / np.pi, 0.0, 1.0)
    ours = np.asarray(dp.render(scene, material, shading="phong", shadows=True, samples=4))
    plain = np.asarray(dp.render(scene, material, shading="phong", samples=4))
    frags = dp.rasterize(scene)
    covered = np.asarray(frags.face_id) >= 0
    lit = []
    for i in range(len(scene.lights.position)):
        one = dp.PointLights(scene.lights.position[i], scene.lights.intensity[i], scene.lights.attenuation[i])
        lit.append(np.asarray(dp.render(dp.Scene(scene.mesh, scene.camera, one, 0.0), material, shading="phong",
                                        shadows=True))[..., 0] > 0)
    partial = partial_pixels(np.asarray(frags.depth))
    near = _near(partial, radius - 1) | partial
    for mark in lit:
        near |= _near(mark, radius)
    inner = covered & ~near
    shadowed = np.any(ours < plain - 1e-9, axis=-1)
    within = np.all(np.abs(ours - theirs) <= 3 * error + 1e-6, axis=-1)
    edges = np.zeros(covered.shape, bool)
    for mark in lit:
        edges |= _near(mark, 1)
    return dict(inner=int(inner.sum()), shadowed=int((shadowed & inner).sum()),
                noise=float(np.median((error / np.maximum(theirs, 1e-12))[inner])),
                within=float(np.mean(within[inner])), theirs=theirs, shadow_edges=edges, partial=partial)
