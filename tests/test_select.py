import numpy as np
import pytest

import diffphong as dp
import fitting
from fitting._select import LADDER, bic, choose
from fitting._verdict import STRUCTURE_MAX

from helpers import DATA

SIZE = 32


def _random_scene(rng, mesh):
    theta, phi = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.7)
    eye = 3.0 * np.array([np.cos(phi) * np.sin(theta), np.sin(phi), np.cos(phi) * np.cos(theta)])
    cam = dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=45.0, width=SIZE, height=SIZE)
    # Lights on the camera's side, so that a highlight is in view.
    lights = [eye + rng.normal(0, 1.2, 3) for _ in range(2)]
    inten = [rng.uniform(0.5, 1.0, 3), rng.uniform(0.2, 0.5, 3)]
    return dp.Scene(mesh, cam, dp.PointLights(np.array(lights), np.array(inten)), rng.uniform(0.05, 0.2))


def _distinct(rng, lo, hi, spread):
    while True:
        c = rng.uniform(lo, hi, 3)
        if np.ptp(c) >= spread:
            return c


def _random_material(rng, rung):
    h = rng.uniform(10, 60)
    if rung == "diffuse":
        return dp.Material(rng.uniform(0.1, 0.4), rng.uniform(0.3, 0.8), 0.0, 1.0)
    if rung == "rgb-diffuse":
        return dp.Material(_distinct(rng, 0.1, 0.4, 0.1), _distinct(rng, 0.3, 0.8, 0.15), 0.0, 1.0)
    if rung == "gray":
        return dp.Material(rng.uniform(0.1, 0.4), rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8), h)
    ra, rd = _distinct(rng, 0.1, 0.4, 0.1), _distinct(rng, 0.3, 0.8, 0.15)
    rs = rng.uniform(0.3, 0.8) if rung == "rgb-white-specular" else _distinct(rng, 0.2, 0.8, 0.2)
    return dp.Material(ra, rd, rs, h)


def _noisy(image, rng, level=0.01):
    t = np.asarray(image)
    return t + level * t.max() * rng.standard_normal(t.shape)


def test_rule_prefers_the_simpler_model_within_two():
    cands = [dict(k=2, bic=-100.0, success=True), dict(k=4, bic=-101.5, success=True), dict(k=8, bic=-90, success=True)]
    assert choose(cands) == 0
    cands[1]["bic"] = -103.0
    assert choose(cands) == 1
    cands[1]["success"] = False
    assert choose(cands) == 0
    assert bic(2.0, 100, 3) == pytest.approx(100 * np.log(0.02) + 3 * np.log(100))


@pytest.mark.parametrize("rung", LADDER)
def test_bic_chooses_the_true_rung(rung):
    mesh = dp.load_mesh(DATA / "sphere.obj")
    rng = np.random.default_rng(["diffuse", "gray", "rgb-white-specular", "rgb", "rgb-diffuse"].index(rung))
    right, trials = 0, 20
    for _ in range(trials):
        scene = _random_scene(rng, mesh)
        target = _noisy(dp.render(scene, _random_material(rng, rung)), rng)
        r = fitting.fit(target, scene, model="auto")
        right += r.model == rung
        assert sum(c["chosen"] for c in r.candidates) == 1 and len(r.candidates) == len(LADDER)
    assert right / trials >= 0.95, f"{rung}: {right}/{trials}"


def test_bic_choice_is_best_on_held_out_pixels():
    mesh = dp.load_mesh(DATA / "sphere.obj")
    rng = np.random.default_rng(7)
    i, j = np.meshgrid(np.arange(SIZE), np.arange(SIZE), indexing="ij")
    train = ((i + j) % 2 == 0).astype(float)
    for rung in LADDER:
        scene = _random_scene(rng, mesh)
        target = _noisy(dp.render(scene, _random_material(rng, rung)), rng)
        chosen = fitting.fit(target, scene, model="auto", mask=train).model
        held = {}
        for name in LADDER:
            r = fitting.fit(target, scene, model=name, mask=train)
            fitted = r.images()[0]  # zero outside the training pixels: re-render instead
            fitted = np.asarray(dp.render(scene, r.material))
            covered = np.asarray(dp.rasterize(scene).mask) & (train == 0)
            held[name] = float(np.sqrt(np.mean((fitted[covered] - target[covered]) ** 2)))
        assert held[chosen] <= 1.01 * min(held.values()), (rung, chosen, held)


@pytest.mark.parametrize("truth_form", ["phong", "blinn"])
def test_specular_form_is_selected(truth_form):
    mesh = dp.load_mesh(DATA / "sphere.obj")
    rng = np.random.default_rng(11)
    scene = _random_scene(rng, mesh)
    target = _noisy(dp.render(scene, dp.Material(0.2, 0.5, 0.6, 40.0), specular=truth_form), rng, 0.005)
    r = fitting.fit(target, scene, specular="auto", model="gray")
    assert r.options["specular"] == truth_form
    assert len(r.candidates) == 2


def test_gouraud_mismatch_is_reported_and_auto_shading_fixes_it():
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=1)  # 80 faces: the highlight falls between vertices
    scene = _random_scene(np.random.default_rng(3), dp.Mesh(ico.vertices, ico.faces))
    target = np.asarray(dp.render(scene, dp.Material(0.2, 0.6, 0.5, 30.0), shading="phong"))
    wrong = fitting.fit(target, scene, shading="gouraud", model="gray")
    assert wrong.explained is False and not wrong.success and "shading='auto'" in wrong.message
    assert wrong.structure > 10 * STRUCTURE_MAX
    right = fitting.fit(target, scene, shading="auto", model="gray")
    assert right.options["shading"] == "phong" and right.explained and right.success and not right.warnings
    assert right.params["h"] == pytest.approx(30.0, rel=1e-6)


def test_model_selection_names_each_candidate_to_the_progress_line():
    """`fitting._progress.stage` hears each candidate as it starts, numbered against all of them: the
    rungs without a specular term (diffuse, rgb-diffuse) are fitted once, so the ladder with two
    specular forms is 8."""
    from fitting._progress import reporting

    mesh = dp.load_mesh(DATA / "sphere.obj")
    rng = np.random.default_rng(5)
    scene = _random_scene(rng, mesh)
    target = _noisy(dp.render(scene, _random_material(rng, "gray")), rng)
    heard = []
    with reporting(heard.append):
        r = fitting.fit(target, scene, model="auto", specular="auto")
    assert heard == ["diffuse / phong (1 of 8)", "rgb-diffuse / phong (2 of 8)", "gray / phong (3 of 8)",
                     "rgb-white-specular / phong (4 of 8)", "rgb / phong (5 of 8)", "gray / blinn (6 of 8)",
                     "rgb-white-specular / blinn (7 of 8)", "rgb / blinn (8 of 8)"]
    assert [c["label"] for c in r.candidates] == [h.split(" (")[0] for h in heard]
