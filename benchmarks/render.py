"""The render benchmark: `rasterize` and `render` (flat, gouraud, phong) beside OpenGL on llvmpipe.

Scenes are icospheres and the Stanford bunny lit by two coloured point lights, in float32 (as
OpenGL). Our Gouraud render uses Blinn specular, the model of OpenGL's fixed-function
lighting, and our Phong render the peer's GLSL shader of the same model, so both images
double as a correctness check: on interior pixels (whose 3x3 neighbourhood shows one face in
our rasterizer) the two must agree to `CHECK_TOLERANCE`.
"""

import numpy as np

from ._common import SHARED, Level, Progress, measure

CHECK_TOLERANCE = 1e-5  # Gouraud + Blinn against fixed-function OpenGL (the check)
# Phong against the GLSL shader, both float32: x^h multiplies the relative rounding of the base by h.
PHONG_TOLERANCE = 5e-5
SPECULAR = {"flat": "blinn", "gouraud": "blinn", "phong": "phong"}
METHOD = {"compiled": "diffphong", "jax": "diffphong (jax path)"}  # "diffphong": the default, the compiled kernel on CPU
LIGHTS = ([[2.0, 2.0, 3.0], [-3.0, 1.0, 1.0]], [[0.8, 0.7, 0.6], [0.3, 0.35, 0.5]])
MATERIAL = (0.2, (0.6, 0.5, 0.3), 0.4, 30.0)
ATTENUATION = (0.5, 0.2, 0.1)  # (kc, kl, kq) of the falloff check: d ~ 2.5-3.8 here, so each term counts


def meshes(spec: tuple, notes: list[str]):
    """`(name, Mesh)` in float32 for icosphere subdivisions and `"bunny"` (where present)."""
    import trimesh

    from diffphong import Mesh, load_mesh

    for item in spec:
        if item == "bunny":
            path = SHARED / "stanford-bunny.obj"
            if not path.exists():
                notes.append(f"The Stanford bunny was skipped: {path} is not present.")
                continue
            m = load_mesh(path).normalized()
            yield "stanford-bunny", Mesh(np.asarray(m.vertices, np.float32), np.asarray(m.faces), np.asarray(m.vertex_normals, np.float32))
        else:
            tm = trimesh.creation.icosphere(subdivisions=item)
            yield f"icosphere-{item}", Mesh(np.asarray(tm.vertices, np.float32), tm.faces)


def scene_at(mesh, size: int, dtype=np.float32, attenuation=(1.0, 0.0, 0.0)):
    """Our benchmark scene: the mesh in front of a gluLookAt camera, two coloured lights, Ia = 0.1
    (`attenuation`: both lights' falloff; default none)."""
    from diffphong import Camera
    from diffphong import PointLights, Scene

    f = lambda x: np.asarray(x, dtype)  # noqa: E731
    camera = Camera(f((0.3, 0.5, 2.8)), f((0, 0, 0)), f((0, 1, 0)), f(45.0), size, size)
    return Scene(mesh, camera, PointLights(f(LIGHTS[0]), f(LIGHTS[1]), f(attenuation)), f(0.1))


def interior(face_id: np.ndarray) -> np.ndarray:
    """Covered pixels whose 3x3 neighbourhood has a single face id."""
    h, w = face_id.shape
    padded = np.pad(face_id, 1, constant_values=-2)
    same = face_id >= 0
    for di in range(3):
        for dj in range(3):
            same &= padded[di : di + h, dj : dj + w] == face_id
    return same


def run(level: Level, rows: list[dict], notes: list[str]) -> str | None:
    """Append one row per measurement to `rows`; return the Mesa version (None without OpenGL)."""
    import jax
    import jax.numpy as jnp

    from diffphong import Material, rasterize, render

    from .gl import GLRenderer, GLUnavailable

    visibility = {b: jax.jit(lambda s, b=b: rasterize(s, backend=b).face_id) for b in ("compiled", "jax")}
    # The floor: read the face ids once and write an (H, W, 3) float32 image once.
    floor = jax.jit(lambda face_id: jnp.where(jnp.broadcast_to((face_id >= 0)[..., None], (*face_id.shape, 3)),
                                              jnp.float32(0.5), jnp.float32(0)))

    f32 = np.float32
    material = Material(f32(MATERIAL[0]), np.asarray(MATERIAL[1], f32), f32(MATERIAL[2]), f32(MATERIAL[3]))
    try:
        gl = GLRenderer()
        mesa = gl.version
    except GLUnavailable as e:
        gl, mesa = None, None
        notes.append(f"OpenGL peer skipped: {e}.")
    found = list(meshes(level.render_meshes, notes))
    progress = Progress(len(found) * len(level.render_sizes) * (2 + len(level.shadings)), "render")
    for name, mesh in found:
        if gl is not None:
            gl.upload(scene_at(mesh, 16))
        for size in level.render_sizes:
            scene = scene_at(mesh, size)
            base = dict(bench="render", scene=name, faces=mesh.num_faces, size=size, pixels=size * size, dtype="float32")
            face_id = np.asarray(rasterize(scene).face_id)
            for backend in ("compiled", "jax"):
                # Visibility alone: under the outer jit XLA drops the fragments nobody reads.
                fn = lambda: visibility[backend](scene).block_until_ready()  # noqa: B023
                rows.append(dict(base, method=METHOD[backend], shading="visibility", coverage=float(np.mean(face_id >= 0)),
                                 **measure(fn, level.repeats, level.budget_s)))
            rows.append(dict(base, bench="backends", method="compiled vs jax",
                             mismatched_pixels=int(np.sum(face_id != np.asarray(rasterize(scene, backend="jax").face_id)))))
            fid = jnp.asarray(face_id)
            rows.append(dict(base, method="floor", shading="floor", **measure(lambda: floor(fid).block_until_ready(),  # noqa: B023
                                                                             level.repeats, level.budget_s)))
            progress.step(f"{name} {size}² raster")
            for shading in level.shadings:
                spec = SPECULAR[shading]
                fn = lambda: render(scene, material, shading=shading, specular=spec).block_until_ready()  # noqa: B023
                rows.append(dict(base, method="diffphong", shading=shading, specular=spec, **measure(fn, level.repeats, level.budget_s)))
                if shading == "gouraud":  # the whole render on the pure-JAX path (GPU/TPU, or no compiler), once per case
                    fn = lambda: render(scene, material, shading=shading, specular=spec, backend="jax").block_until_ready()  # noqa: B023
                    rows.append(dict(base, method=METHOD["jax"], shading=shading, specular=spec,
                                     **measure(fn, level.repeats, level.budget_s)))
                if gl is not None:
                    gl.setup(scene, material, shading)
                    t = measure(gl.draw, level.repeats, level.budget_s)
                    peer = "glsl" if shading == "phong" else "fixed-function"
                    rows.append(dict(base, method="opengl-llvmpipe", shading=shading, specular=spec, note=peer, **t))
                    if shading in ("gouraud", "phong"):
                        ours = np.asarray(render(scene, material, shading=shading, specular=spec))
                        rows.append(_check(base, shading, spec, ours, gl.draw(), face_id))
                        lit = scene_at(mesh, size, attenuation=ATTENUATION)  # GL_*_ATTENUATION against our falloff
                        gl.setup(lit, material, shading)
                        ours = np.asarray(render(lit, material, shading=shading, specular=spec))
                        rows.append(_check(base, shading, spec, ours, gl.draw(), face_id, ATTENUATION))
                progress.step(f"{name} {size}² {shading}")
    progress.close()
    return mesa


def _check(base: dict, shading: str, specular: str, ours: np.ndarray, theirs: np.ndarray, face_id: np.ndarray,
           attenuation=None) -> dict:
    tol = CHECK_TOLERANCE if shading == "gouraud" else PHONG_TOLERANCE
    inner = interior(face_id)
    diff = np.abs(ours.astype(np.float64) - theirs.astype(np.float64)).max(axis=-1)
    covered_ours, covered_gl = face_id >= 0, theirs.max(axis=-1) > 0
    worst = float(diff[inner].max()) if inner.any() else float("nan")
    return dict(
        base, bench="check", shading=shading, specular=specular,
        method="diffphong vs opengl" + ("" if attenuation is None else f", attenuation {attenuation}"),
        interior_pixels=int(inner.sum()), max_abs_diff=worst,
        coverage_mismatch=int(np.sum(covered_ours != covered_gl)),
        tolerance=tol, passed=bool(worst <= tol) if inner.any() else None,
    )
