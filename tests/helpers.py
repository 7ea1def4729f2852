"""Slow, obviously-correct references and a catalog of problems with known answers."""

import numpy as np


def camera_rays(eye, target, up, fov_y, width, height):
    """Unit-forward ray directions through every pixel centre, (H, W, 3), float64."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    t = np.tan(np.deg2rad(fov_y) / 2)
    j, i = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    x = (2 * j / width - 1) * t * width / height
    y = (1 - 2 * i / height) * t
    return f + x[..., None] * s + y[..., None] * u  # component along f is exactly 1


def ray_cast(vertices, faces, eye, target, up, fov_y, width, height):
    """Per pixel: nearest face hit by the ray through its centre (Moller-Trumbore), its 3D
    barycentrics and depth along the forward axis, and how close the hit was to an edge.

    **Returns:** `(face_id (H, W), bary (H, W, 3), depth (H, W), margin (H, W))`.
    """
    v = np.asarray(vertices, np.float64)
    tri = v[np.asarray(faces)]
    d = camera_rays(eye, target, up, fov_y, width, height).reshape(-1, 1, 3)
    o = np.asarray(eye, np.float64)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2[None])
    det = np.sum(e1[None] * p, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1 / det
        s = o - tri[:, 0]
        b1 = np.sum(s[None] * p, axis=-1) * inv
        q = np.cross(s, e1)
        b2 = np.sum(d * q[None], axis=-1) * inv
        t = np.sum(e2 * q, axis=-1)[None] * inv
    b0 = 1 - b1 - b2
    hit = (det != 0) & (b0 > 0) & (b1 > 0) & (b2 > 0) & (t > 0)
    depth = np.where(hit, t, np.inf)
    best = np.argmin(depth, axis=1)
    rows = np.arange(depth.shape[0])
    covered = np.isfinite(depth[rows, best])
    face_id = np.where(covered, best, -1)
    bary = np.stack([b0[rows, best], b1[rows, best], b2[rows, best]], axis=-1) * covered[:, None]
    margin = np.where(covered, np.min(np.abs(np.stack([b0, b1, b2]))[:, rows, best], axis=0), 0)
    shape = (height, width)
    return face_id.reshape(shape), bary.reshape(shape + (3,)), depth[rows, best].reshape(shape), margin.reshape(shape)


def phong_reference(p, n, eye, light_pos, light_int, ambient, ra, rd, rs, h, specular="phong"):
    """The seed's formula at one point with explicit loops over lights and channels."""
    p, n, eye = (np.asarray(a, np.float64) for a in (p, n, eye))
    n = n / np.linalg.norm(n)
    e = (eye - p) / np.linalg.norm(eye - p)
    ra, rd, rs, ambient = (np.broadcast_to(np.asarray(a, np.float64), (3,)) for a in (ra, rd, rs, ambient))
    out = ambient * ra
    for lp, li in zip(np.asarray(light_pos, np.float64), np.asarray(light_int, np.float64)):
        li = np.broadcast_to(li, (3,))
        l = (lp - p) / np.linalg.norm(lp - p)
        nl = float(n @ l)
        if specular == "phong":
            r = 2 * nl * n - l
            c = max(float(r @ e), 0.0)
        else:
            hv = (l + e) / np.linalg.norm(l + e)
            c = max(float(n @ hv), 0.0)
        spec = c**h if nl > 0 else 0.0
        out = out + li * (rd * max(nl, 0.0) + rs * spec)
    return out


# --- A catalog of fitting problems with known materials ---------------------------------

import pathlib  # noqa: E402
from dataclasses import dataclass  # noqa: E402

DATA = pathlib.Path(__file__).resolve().parents[1] / "data" / "meshes"
SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "meshes"

LIGHTS = {
    "one-white": ([[2.0, 2.5, 3.0]], [1.0]),
    "two-coloured": ([[2.0, 2.0, 3.0], [-3.0, 0.7, 1.3]], [[1.0, 0.85, 0.7], [0.25, 0.35, 0.6]]),
    "three-mixed": ([[2.0, 2.0, 3.0], [-2.5, 1.2, 2.0], [0.3, -2.5, 2.5]], [[0.9, 0.9, 0.9], [0.5, 0.3, 0.2], 0.4]),
}

MATERIALS = {
    "gray": dict(ra=0.25, rd=0.6, rs=0.45, h=25.0),
    "rgb": dict(ra=(0.2, 0.25, 0.3), rd=(0.7, 0.45, 0.3), rs=(0.5, 0.55, 0.6), h=40.0),
}


@dataclass(frozen=True)
class Case:
    """One synthetic problem: mesh, shading, specular form, model and lights."""

    mesh: str
    shading: str
    specular: str
    model: str
    lights: str
    crease_angle: float | None = None
    size: int = 40

    @property
    def id(self) -> str:
        return f"{self.mesh.split('.')[0]}-{self.shading}-{self.specular}-{self.model}-{self.lights}"


CATALOG = [
    Case("sphere.obj", "phong", "phong", "gray", "one-white"),
    Case("sphere.obj", "gouraud", "blinn", "rgb", "two-coloured"),
    Case("sphere.obj", "flat", "phong", "rgb", "three-mixed"),
    Case("torus.obj", "phong", "blinn", "rgb", "two-coloured"),
    Case("torus.obj", "gouraud", "phong", "gray", "three-mixed"),
    Case("cylinder.obj", "phong", "phong", "rgb", "two-coloured", crease_angle=30.0),
    Case("cylinder.obj", "gouraud", "blinn", "gray", "two-coloured", crease_angle=30.0),
    Case("suzanne.obj", "phong", "blinn", "gray", "two-coloured"),
    Case("spot.obj", "gouraud", "phong", "rgb", "one-white"),
]


def load_case_mesh(case: Case):
    import diffphong as dp

    path = DATA / case.mesh if (DATA / case.mesh).exists() else SHARED / case.mesh
    if not path.exists():
        return None
    return dp.load_mesh(path, crease_angle=case.crease_angle).normalized()


def case_scene(case: Case, mesh, eye=(0.6, 1.0, 2.8)):
    import diffphong as dp

    cam = dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=50.0, width=case.size, height=case.size)
    pos, inten = LIGHTS[case.lights]
    inten = [np.broadcast_to(np.asarray(i, float), (3,)) for i in inten]
    return dp.Scene(mesh, cam, dp.PointLights(np.array(pos), np.array(inten)), (0.15, 0.15, 0.2))


def case_truth(case: Case) -> dict:
    return MATERIALS[case.model]


def case_problem(case: Case):
    """`(scene, truth, target)`: the case's scene, its true material and the render of it;
    skips the test where the case's mesh is absent."""
    import diffphong as dp
    import pytest

    mesh = load_case_mesh(case)
    if mesh is None:
        pytest.skip(f"{case.mesh} not present")
    scene = case_scene(case, mesh)
    truth = dp.Material(**case_truth(case))
    return scene, truth, dp.render(scene, truth, shading=case.shading, specular=case.specular)


def relative_errors(params: dict, truth: dict) -> dict:
    """Per-parameter relative error of a fit's `params` against a material dict."""
    out = {}
    for key, value in truth.items():
        value = np.broadcast_to(np.asarray(value, float), (3,)) if key != "h" else np.asarray([value])
        if key == "h":
            got = [params["h"]]
        elif key in params:
            got = [params[key]] * 3
        else:
            got = [params[f"{key}_{c}"] for c in "rgb"]
        out[key] = float(np.max(np.abs(np.asarray(got) - value) / np.abs(value)))
    return out


class KillsWorker:
    """Unpickling this object ends the process at once: a worker that crashes mid-job."""

    def __reduce__(self):
        import os

        return (os._exit, (3,))


class CompileCounter:
    """Executables JAX makes (compiled or loaded) from now on, counted by a `jax.monitoring` listener."""

    def __init__(self):
        import jax

        self.n = 0
        jax.monitoring.register_event_duration_secs_listener(self._on)

    def _on(self, event, duration, **kwargs):
        self.n += event == "/jax/core/compile/backend_compile_duration"


def blocked_by_hand(origins, skips, light, vertices, faces, offset) -> np.ndarray:
    """The slow reference: each segment origin -> light against every triangle (numpy float64,
    Moller-Trumbore), hits nearer than `offset` to the origin and the point's own face not counted."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    out = np.zeros(len(origins), bool)
    for i, (o, skip) in enumerate(zip(origins, skips)):
        d = light - o
        p = np.cross(d, e2)
        det = np.einsum("fk,fk->f", e1, p)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = o - a
            u = np.einsum("fk,fk->f", s, p) / det
            q = np.cross(s, e1)
            v = (q @ d) / det
            t = np.einsum("fk,fk->f", e2, q) / det
            hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > offset / np.linalg.norm(d)) & (t < 1)
        if skip >= 0:
            hit[skip] = False
        out[i] = hit.any()
    return out
