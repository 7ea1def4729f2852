"""Size classes: a fit's programs run on a class of image sizes and row counts, not one shape.

The canvas rasterization (`canvas_face_ids`, `pixel_fragments`) is checked against `rasterize`
itself, the tiled passes against one pass over every row, and the whole fit by counting what
JAX compiles for a new size of a known class.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp
import fitting
from diffphong import _compiled
from diffphong.lighting import canvas_face_ids, pixel_fragments
from fitting import _tiles
from fitting._closed_form import evaluate
from fitting._linear import normal_equations
from fitting._model import get_model
from fitting._terms import Terms

from helpers import Case, CompileCounter, case_scene, load_case_mesh

CASE = Case("sphere.obj", "phong", "phong", "gray", "one-white")
TRUTH = dp.Material(ra=0.2, rd=0.6, rs=0.5, h=20.0)
SIZES = [(37, 23), (64, 64), (100, 31), (17, 90)]


def _scene(width, height, dtype=np.float64, mesh=None):
    mesh = load_case_mesh(CASE) if mesh is None else mesh
    cam = dp.Camera.look_at(np.asarray((0.6, 1.0, 2.8), dtype), np.zeros(3, dtype), np.asarray((0, 1, 0), dtype),
                            fov_y=50.0, width=width, height=height)
    s = case_scene(CASE, mesh)
    return dp.Scene(mesh, cam, s.lights, s.ambient)


def _canonical(scene):
    from fitting._problem import canonical

    return canonical(scene)


@pytest.mark.parametrize("backend", ["compiled", "jax"])
def test_canvas_face_ids_are_rasterize_s(backend):
    if backend == "compiled" and not _compiled.available():
        pytest.skip("the C++ kernel is not built")
    capacity = _tiles.row_class(max(w * h for w, h in SIZES))
    run = jax.jit(lambda s, size: canvas_face_ids(s, size, capacity, backend=backend))
    for w, h in SIZES:  # one program for all four sizes
        scene = _scene(w, h)
        want = np.asarray(dp.rasterize(scene, backend=backend).face_id)
        got = np.asarray(run(_canonical(scene), np.asarray([w, h], np.int32)))
        assert np.array_equal(got[: w * h].reshape(h, w), want), (w, h)
        assert np.all(got[w * h:] == -1)
        assert np.mean(want >= 0) > 0.1
    assert run._cache_size() == 1


def test_canvas_face_ids_in_float32_agree_with_rasterize():
    # The size enters the projection as a float32 quotient here, as a Python float there: an
    # ulp's difference can move a pixel centre lying on an edge to the face beside it.
    capacity = _tiles.row_class(64 * 64)
    mesh = load_case_mesh(CASE)
    mesh = dp.Mesh(np.asarray(mesh.vertices, np.float32), mesh.faces,
                   vertex_normals=np.asarray(mesh.vertex_normals, np.float32))
    scene = _scene(64, 48, np.float32, mesh)
    want = np.asarray(dp.rasterize(scene).face_id)
    got = np.asarray(canvas_face_ids(_canonical(scene), np.asarray([64, 48], np.int32), capacity))[: 64 * 48]
    assert np.mean(got.reshape(48, 64) != want) <= 1e-3
    assert np.array_equal(got.reshape(48, 64) >= 0, want >= 0)


def test_an_image_larger_than_its_canvas_is_an_error():
    if not _compiled.available():
        pytest.skip("the C++ kernel is not built")
    scene = _canonical(_scene(40, 40))
    with pytest.raises(Exception, match="does not fit a canvas of 1024"):
        jax.block_until_ready(canvas_face_ids(scene, np.asarray([40, 40], np.int32), 1024, backend="compiled"))


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_pixel_fragments_are_rasterize_s(projection):
    w, h = 53, 29
    scene = _scene(w, h)
    if projection == "orthographic":
        c = scene.camera
        scene = dp.Scene(scene.mesh, dp.Camera.orthographic(c.eye, c.target, c.up, 2.5, w, h), scene.lights,
                         scene.ambient)
    frags = dp.rasterize(scene)
    face = np.asarray(frags.face_id).reshape(-1)
    pixel = np.arange(w * h, dtype=np.int32)
    bary, lam, depth = pixel_fragments(_canonical(scene), face, pixel, np.asarray([w, h], np.int32))
    covered = face >= 0
    np.testing.assert_allclose(np.asarray(bary).T[covered], np.asarray(frags.bary).reshape(-1, 3)[covered],
                               rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(lam).T[covered], np.asarray(frags.bary_screen).reshape(-1, 3)[covered],
                               rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(depth)[covered], np.asarray(frags.depth).reshape(-1)[covered], rtol=1e-14)
    assert np.all(np.isinf(np.asarray(depth)[~covered]))


def test_row_classes_pad_at_most_a_fifth_of_the_work():
    for n in [257, 300, 1000, 1025, 4097, 39_100, 262_145, 625_782, 1_048_576, 1_048_577]:
        capacity = _tiles.row_class(n)
        assert capacity >= n and capacity // _tiles.GROWTH < n or capacity == _tiles.SMALLEST
        work = _tiles.tiles_for(n, capacity) * _tiles.tile_rows(capacity)
        assert work >= n and (work - n) / work <= 0.2, n
    # 32x32 to 1024x1024 on the bundled scene: 612 to 625,782 rows, six classes
    assert len({_tiles.row_class(n) for n in range(612, 625_783, 97)}) == 6


def _random_terms(rows, used, j=2, seed=0):
    rng = np.random.default_rng(seed)

    def arr(*shape):
        a = rng.uniform(0.05, 1, shape)
        a[..., used:] = 0
        return jnp.asarray(a)

    base = arr(j, rows)
    base = base.at[:, :7].set(0)  # some rows without a highlight (B = 0)
    target = np.where(np.arange(rows)[:, None] < used, rng.uniform(0, 1, (rows, 3)), 0)
    weight = np.where(np.arange(rows)[:, None] < used, rng.uniform(0.5, 2, (rows, 3)), 0)
    return Terms(arr(3, rows), arr(3, rows), arr(j, 3, rows), base), jnp.asarray(target), jnp.asarray(weight)


@pytest.mark.parametrize("model_name", ["gray", "rgb", "diffuse"])
def test_tiled_passes_equal_one_pass_over_every_row(model_name):
    model = get_model(model_name)
    capacity, used = 4096, 1300  # 6 of the class's 16 tiles hold rows
    terms, target, weight = _random_terms(capacity, used)
    tiles = _tiles.tiles_for(used, capacity)
    tiled = Terms(terms.ambient, terms.diffuse, terms.coef, terms.base, terms.log, jnp.int32(tiles))
    theta = jnp.asarray(np.r_[np.linspace(0.2, 0.7, model.num_linear), [25.0] if model.has_h else []])
    for robust in (None, lambda r: jnp.arcsinh(r)):
        one = evaluate(model, terms, target, jnp.sqrt(weight), theta, robust)
        many = evaluate(model, tiled, target, jnp.sqrt(weight), theta, robust)
        np.testing.assert_allclose(np.asarray(tiled.untile(many[0])), np.asarray(one[0]), rtol=1e-13, atol=1e-15)
        for a, b in zip(many[1:], one[1:]):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
    h = jnp.asarray(25.0)
    for a, b in zip(normal_equations(model, tiled, target, weight, h), normal_equations(model, terms, target, weight, h)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)


def test_a_new_size_of_a_known_class_compiles_nothing():
    compiles = CompileCounter()
    mesh = load_case_mesh(CASE)
    results = []
    for k, (w, h) in enumerate([(100, 100), (97, 121), (120, 104)]):  # one class of pixels and of rows
        scene = _scene(w, h, mesh=mesh)
        target = np.asarray(dp.render(scene, TRUTH, shading=CASE.shading, specular=CASE.specular))
        before = compiles.n
        results.append(fitting.fit(target, scene, shading=CASE.shading, specular=CASE.specular, model="gray"))
        if k == 0:
            assert compiles.n > before  # the first of the class compiles its programs
        else:
            assert compiles.n == before, (w, h)
    for r in results:
        assert r.success
        np.testing.assert_allclose([r.params["rd"], r.params["h"]], [0.6, 20.0], rtol=1e-6)
    # Compile time in full: the first fit's covers the solve's and the other programs' (the solve
    # compiles in a thread beside the start, so its own figure may overlap them), and is part
    # of its wall time; the fits that compiled nothing report none.
    first = results[0]
    assert first.compile_seconds * 0.8 <= first.compile_wall_seconds <= first.wall_seconds
    assert first.compile_wall_seconds > 0.5 * first.wall_seconds
    assert all(r.compile_wall_seconds == 0 for r in results[1:])
    assert f"({first.compile_wall_seconds:.2f} s compiling in all)" in first.summary()
