import re

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import diffphong as dp
import fitting
from fitting import _fit as fit_module
from fitting._model import get_model, predict

from helpers import DATA, Case, blocked_by_hand, case_problem, case_truth, relative_errors

SPHERE = Case("sphere.obj", "phong", "phong", "gray", "two-coloured")


def _noisy(target, sigma, seed):
    rng = np.random.default_rng(seed)
    t = np.asarray(target)
    return t + sigma * rng.standard_normal(t.shape)


@pytest.mark.parametrize("model", ["gray", "rgb"])
def test_one_percent_noise_truth_within_three_stderr(model):
    case = Case("sphere.obj", "phong", "phong", model, "two-coloured", size=48)
    scene, truth, target = case_problem(case)
    sigma = 0.01 * float(np.max(target))
    r = fitting.fit(_noisy(target, sigma, 0), scene, model=model)
    assert r.success
    t = get_model(model).theta_from_material(truth)
    for name, value in zip(r.names, t):
        assert np.isfinite(r.stderr[name]) and r.stderr[name] > 0
        assert abs(r.params[name] - value) <= 3 * r.stderr[name], (name, r.params[name], value, r.stderr[name])
    assert r.rmse == pytest.approx(sigma, rel=0.1)


COVERAGE_99 = (0.932, 0.966)  # the 99% binomial interval of 0.95 coverage at n = 1,000


def test_intervals_are_calibrated_per_parameter_over_a_thousand_fits():
    """Each parameter's 95% interval (`params +/- 1.96 stderr`) holds the truth in a fraction of
    1,000 seeded fits (24x24, 1% noise) inside the 99% binomial interval of 0.95 (0.932-0.966),
    for every parameter on its own. The check has teeth: any one parameter's standard error
    scaled by 0.8 (coverage ~0.88) or by 1.25 (~0.986) leaves it."""
    case = Case("sphere.obj", "phong", "phong", "gray", "two-coloured", size=24)
    scene, truth, target = case_problem(case)
    sigma = 0.01 * float(np.max(target))
    t = get_model("gray").theta_from_material(truth)
    results = fitting.fit_many([(_noisy(target, sigma, 1000 + seed), scene) for seed in range(1000)], model="gray")
    assert all(r.success and all(r.identifiable.values()) for r in results)
    z = np.array([[(r.params[n] - v) / r.stderr[n] for n, v in zip(r.names, t)] for r in results])  # (1000, 4)

    def covered(zk):
        return float(np.mean(np.abs(zk) <= 1.959964))

    lo, hi = COVERAGE_99
    for k, name in enumerate(results[0].names):
        assert lo <= covered(z[:, k]) <= hi, (name, covered(z[:, k]))
        assert not lo <= covered(z[:, k] / 0.8) <= hi and not lo <= covered(z[:, k] / 1.25) <= hi, name


def _plane_scene(eye, size=40):
    v = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    n = 8  # a subdivided plane, so Gouraud has vertices inside
    xs = np.linspace(-1, 1, n + 1)
    gx, gy = np.meshgrid(xs, xs)
    v = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    f = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * (n + 1) + j, i * (n + 1) + j + 1, (i + 1) * (n + 1) + j + 1, (i + 1) * (n + 1) + j
            f += [[a, b, c], [a, c, d]]
    mesh = dp.Mesh(v, np.array(f))
    cam = dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=60.0, width=size, height=size)
    return dp.Scene(mesh, cam, dp.PointLights([[0.2, 0.1, 2.0]], [1.0]), 0.2)


def test_joint_views_pin_down_what_one_view_cannot():
    truth = dp.Material(0.3, 0.5, 0.6, 30.0)
    side = _plane_scene((0.0, -3.0, 0.6))  # grazing: the mirror direction misses this camera
    top = _plane_scene((0.3, 0.4, 3.0))  # this one sees the highlight
    t_side, t_top = dp.render(side, truth), dp.render(top, truth)
    alone = fitting.fit(t_side, side, model="gray")
    assert not alone.identifiable["h"] and "highlight" in alone.reasons["h"]
    assert not alone.identifiable["rs"]
    assert alone.stderr["h"] == np.inf
    joint = fitting.fit([t_side, t_top], [side, top], model="gray")
    assert joint.success and all(joint.identifiable.values())
    errors = relative_errors(joint.params, dict(ra=0.3, rd=0.5, rs=0.6, h=30.0))
    assert max(errors.values()) <= 1e-6, errors


def test_rs_zero_flags_h_not_identifiable():
    scene, _, _ = case_problem(SPHERE)
    target = np.asarray(dp.render(scene, dp.Material(0.3, 0.6, 0.0, 20.0)))
    results = fitting.fit_many([(_noisy(target, 0.01 * target.max(), s), scene) for s in range(30)], model="gray")
    for r in results:
        assert r.success and r.explained, r.message
        assert not r.identifiable["h"] and r.reasons["h"].startswith("rs ~ 0: h has no effect (")
        assert r.stderr["h"] == np.inf
        assert r.num_steps < 256  # a finite stopping rule: no wandering in h until max_steps
        assert 1 <= r.params["h"] <= 1e4
        # One covariance: the rule read the reported intervals (or rs sits exactly at 0).
        assert r.params["rs"] - 1.96 * r.stderr["rs"] <= 0 or "BIC" in r.reasons["h"] or r.params["rs"] == 0
        assert max(abs(r.params["ra"] - 0.3) / 0.3, abs(r.params["rd"] - 0.6) / 0.6) < 0.05
    reasons = {r.reasons["h"].split("(")[1].split()[0] for r in results}
    assert len(reasons) >= 2, reasons  # more than one branch of the rule was exercised


def test_truth_at_the_bound_h_1_is_recovered():
    scene, _, _ = case_problem(SPHERE)
    truth = dict(ra=0.3, rd=0.6, rs=0.4, h=1.0)
    r = fitting.fit(np.asarray(dp.render(scene, dp.Material(**truth))), scene, model="gray")
    assert r.success and r.explained, r.message
    assert max(relative_errors(r.params, truth).values()) <= 1e-6
    assert r.num_steps < 256


def test_confounded_ambient_and_diffuse_are_flagged():
    # An orthographic view of a plane under a distant light: N.L is constant, so ambient and
    # diffuse have proportional columns.
    v = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]])
    mesh = dp.Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))
    cam = dp.Camera.orthographic((0, 0, 3), (0, 0, 0), ortho_height=3.0, width=24, height=24)
    scene = dp.Scene(mesh, cam, dp.PointLights([[0.0, 0.0, 1e6]], [1.0]), 0.2)
    target = _noisy(dp.render(scene, dp.Material(0.3, 0.5, 0.0)), 0.001, 0)
    r = fitting.fit(target, scene, model="diffuse")
    assert not all(r.identifiable.values())
    assert any("confounded" in why for why in r.reasons.values())
    assert r.condition_number > 1e6


def test_saturated_ldr_target_is_recovered_with_the_automatic_mask(tmp_path):
    scene, _, _ = case_problem(SPHERE)
    truth = dp.Material(0.3, 0.7, 0.8, 20.0)
    bright = dp.Scene(scene.mesh, scene.camera, dp.PointLights(scene.lights.position, scene.lights.intensity * 1.3), scene.ambient)
    target = np.asarray(dp.render(bright, truth))
    assert target.max() > 1.0
    path = dp.write_image(tmp_path / "target.png", target, bits=16)
    r = fitting.fit(path, bright, model="gray")
    assert r.masked_saturated > 0
    assert r.success
    errors = relative_errors(r.params, dict(ra=0.3, rd=0.7, rs=0.8, h=20.0))
    assert max(errors.values()) < 2e-3, errors


def test_nonfinite_target_pixels_are_masked_and_counted():
    scene, truth, target = case_problem(SPHERE)
    t = np.array(target)
    covered = np.argwhere(np.asarray(dp.rasterize(scene).mask))
    for i, j in covered[:5]:
        t[i, j, 1] = np.nan
    t[tuple(covered[6])] = np.inf
    r = fitting.fit(t, scene, model="gray")
    assert r.masked_nonfinite == 6
    assert max(relative_errors(r.params, case_truth(SPHERE)).values()) <= 1e-6


def test_second_fit_does_not_retrace(monkeypatch):
    calls = []
    original = fit_module._solve

    def counting(*args, **kwargs):
        out = original(*args, **kwargs)
        calls.append(out)
        return out

    monkeypatch.setattr(fit_module, "_solve", counting)
    monkeypatch.setattr(fit_module, "_COMPILED", fit_module._LRU(32))
    scene, truth, target = case_problem(SPHERE)
    first = fitting.fit(target, scene, model="gray")
    second = fitting.fit(np.asarray(target) * 0.9, scene, model="gray")
    assert len(calls) == 1
    # The solve's output is a Module whose result is the index of optimistix's RESULTS item.
    assert isinstance(calls[0], fit_module.Solved) and calls[0].result.dtype == jnp.int32
    assert first.compile_seconds > 0 and second.compile_seconds == 0.0
    assert second.params["rd"] == pytest.approx(0.9 * first.params["rd"], rel=1e-6)


def test_wall_time_covers_the_whole_call_and_its_parts(monkeypatch):
    """`wall_seconds` is the whole `fit` call (within a timer around it), at least its parts; under model
    selection the parts are summed over every candidate, and the summary prints the whole and the part."""
    import time

    from fitting import _select

    fitted = []

    def recording(*args, **kwargs):
        fitted.append(_select_fit_problem(*args, **kwargs))
        return fitted[-1]

    _select_fit_problem = _select.fit_problem
    monkeypatch.setattr(_select, "fit_problem", recording)
    monkeypatch.setattr(fit_module, "_COMPILED", fit_module._LRU(32))  # every candidate compiles its solve
    scene, truth, target = case_problem(SPHERE)
    for model in ("gray", "auto"):
        fitted.clear()
        start = time.perf_counter()
        r = fitting.fit(target, scene, model=model)
        outer = time.perf_counter() - start
        assert r.compile_seconds > 0
        assert r.compile_seconds + r.run_seconds + r.setup_seconds <= r.wall_seconds <= outer
        assert f", {r.wall_seconds:.2f} s in all, of which {r.compile_seconds:.2f} s compiling the solve" in r.summary()
    assert len(fitted) == 5  # the ladder
    assert r.compile_seconds == pytest.approx(sum(f.compile_seconds for f in fitted), rel=1e-12)
    assert r.run_seconds == pytest.approx(sum(f.run_seconds for f in fitted), rel=1e-12)
    assert np.isnan(fitted[0].wall_seconds)  # a result not returned by fit(): no wall time to give


# Measured (sphere, 40x40, two lights, noise-free, float32, default solver, 2026-12-18): max relative
# error 4.8e-7 at h = 1, 1.2e-7 at 3, 2.7e-6 at 30, 4.7e-5 at 300, 1.3e-4 at 1000 (the start grid
# holds h = 1000 exactly and the solve stops at once: the float32 normal equations of the linear
# part then limit it). Each bound is about 3x its measured error (float32 rounding moves them).
FLOAT32_ERROR = {1.0: 1.5e-6, 3.0: 1.5e-6, 30.0: 8e-6, 300.0: 1.5e-4, 1000.0: 4e-4}


@pytest.mark.parametrize("h", sorted(FLOAT32_ERROR))
def test_float32_fit(h):
    scene, _, _ = case_problem(SPHERE)
    to32 = lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
    scene32 = jax.tree.map(to32, scene)
    truth = dict(ra=0.25, rd=0.6, rs=0.45, h=h)
    target = np.asarray(dp.render(scene32, jax.tree.map(to32, dp.Material(**truth))))
    r = fitting.fit(target, scene32, model="gray")
    error = max(relative_errors(r.params, truth).values())
    assert r.success and r.explained, r.message
    assert error < FLOAT32_ERROR[h], error


def test_float32_target_fitted_in_float64_is_explained():
    """A float32 render (as an EXR file or another renderer holds one) fitted with the float64
    scene, as float32 and as the same values in a float64 array (what a user with x64 on
    passes): explained both ways. The float64 array's values lie on float32's lattice, whose
    rounding (structured: 29 > 2 without it as a floor) is the noise floor, and the systematic
    residual, ~3e-8 of the peak, is far under the default tolerance (1e-3) either way."""
    scene, _, _ = case_problem(SPHERE)
    to32 = lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
    truth = dict(ra=0.25, rd=0.6, rs=0.45, h=35.0)
    target = np.asarray(dp.render(jax.tree.map(to32, scene), jax.tree.map(to32, dp.Material(**truth))))
    assert target.dtype == np.float32
    r = fitting.fit(target, scene, model="gray")
    assert r.success and r.explained, r.message
    assert max(relative_errors(r.params, truth).values()) < 2e-5  # measured 2.9e-6 (5.2e-6 before the last step was skipped at a stationary point)
    wide = fitting.fit(target.astype(np.float64), scene, model="gray")
    assert wide.success and wide.explained, wide.message
    assert wide.structure < 2.0 and wide.systematic < 1e-6, (wide.structure, wide.systematic)  # 1.21, 2.9e-8
    for bad in (-1e-3, 1.0, "1e-4", float("nan"), True):
        with pytest.raises(fitting.FitError, match="tolerance"):
            fitting.fit(target, scene, model="gray", tolerance=bad)


def test_tolerance_sets_the_size_of_a_misfit_worth_a_failure():
    """A Blinn highlight fitted as Phong, noise-free (40x40): significant (structure >> 2) and its
    systematic residual 8.8e-3 of the peak; failed at the default tolerance (1e-3), explained
    with a tolerance above it, and the message gives both figures."""
    scene, truth, _ = case_problem(SPHERE)
    target = dp.render(scene, truth, shading="phong", specular="blinn")
    r = fitting.fit(target, scene, model="gray", specular="phong")
    assert not r.success and r.explained is False and r.structure > 5 and 3e-3 < r.systematic < 3e-2, r.systematic  # systematic 8.8e-3
    assert f"{r.systematic:.2g} of the target's peak (tolerance 0.001" in r.message
    lenient = fitting.fit(target, scene, model="gray", specular="phong", tolerance=2 * r.systematic)
    assert lenient.explained and lenient.systematic == pytest.approx(r.systematic, rel=1e-6)


def test_encodings_are_read_from_the_data():
    """`fitting._encoding`: the coarsest lattice that holds every value, and its rounding step,
    against steps computed by hand (the sRGB decode of a code's two half-way points; 2^-10 and
    2^-23 of a value in [1, 2) for half and float32; 2^(e - 8) for RGBE)."""
    from fitting._encoding import detect, of_array

    rng = np.random.default_rng(0)
    codes = rng.integers(0, 256, (16, 16, 3))
    srgb8 = np.asarray(dp.srgb_to_linear(codes / 255.0))
    values = rng.uniform(1.0, 2.0, (16, 16, 3))
    cases = [(srgb8, "srgb8"), (srgb8.astype(np.float32), "srgb8"), (codes.astype(np.uint8), "srgb8"),
             (np.asarray(dp.srgb_to_linear(rng.integers(0, 65536, (16, 16, 3)) / 65535.0)), "srgb16"),
             (values.astype(np.float16).astype(np.float64), "half"), (values.astype(np.float32).astype(np.float64), "float32"),
             (values.astype(np.float32), "float32"), (values, "float64")]
    for a, kind in cases:
        assert of_array(a).kind == kind, (a.dtype, kind)
    c = 200
    step = detect(srgb8).step(np.full((1, 3), dp.srgb_to_linear(c / 255.0)))
    want = dp.srgb_to_linear((c + 0.5) / 255) - dp.srgb_to_linear((c - 0.5) / 255)
    assert step == pytest.approx(np.full((1, 3), want), rel=1e-9)
    assert detect(values.astype(np.float16).astype(np.float64)).step(np.full((1, 3), 1.5)) == pytest.approx(2.0**-10)
    assert detect(values.astype(np.float32)).step(np.full((1, 3), 1.5)) == pytest.approx(2.0**-23)
    # RGBE: 8-bit mantissas of the largest channel's exponent (2^1 for 1.5, so steps of 2^-7).
    mant = rng.integers(0, 256, (16, 16, 3)).astype(np.float64)
    mant[..., 0] = rng.integers(128, 256, (16, 16))  # the largest channel: exponent 1 after scaling
    rgbe = (mant + 0.5) * 2.0**-7
    assert detect(rgbe).kind == "rgbe" and detect(rgbe).step(rgbe[:1, 0]) == pytest.approx(np.full((1, 3), 2.0**-7))


def test_jpeg_compression_error_is_predicted_from_the_files_tables(tmp_path):
    """`Encoding.compression_variance` from a JPEG file's own DQT tables (quality 50-95, 4:4:4,
    written by libjpeg through OpenImageIO) against the error libjpeg actually leaves on a matte
    render of the default scene: the mean squared error over the object within a factor 1.6 of
    the prediction (measured 0.65-0.89: the model is a little conservative)."""
    import OpenImageIO as oiio

    from fitting._encoding import Encoding, jpeg_tables, of_file

    scene, *_ = dp.load_scene(dp.DEFAULT_SCENE)
    t = np.asarray(dp.render(scene, dp.Material(0.1, 0.5, 0.0, 1.0)))
    on = t.max(axis=-1) > 0
    codes = np.rint(dp.linear_to_srgb(np.clip(t, 0, 1)) * 255).astype(np.uint8)
    for quality in (50, 75, 95):
        path = str(tmp_path / f"q{quality}.jpg")
        spec = oiio.ImageSpec(t.shape[1], t.shape[0], 3, "uint8")
        spec.attribute("Compression", f"jpeg:{quality}")
        spec.attribute("jpeg:subsampling", "4:4:4")
        out = oiio.ImageOutput.create(path)
        assert out.open(path, spec) and out.write_image(codes) and out.close()
        encoding = of_file(dp.read_image_info(path), path)
        assert encoding.jpeg == jpeg_tables(path) and len(encoding.jpeg) == 3
        predicted = encoding.compression_variance(t) + encoding.step(t) ** 2 / 12
        observed = (np.asarray(dp.read_image(path), np.float64) - t) ** 2
        ratio = observed[on].mean() / predicted[on].mean()
        assert 1 / 1.6 < ratio < 1.6, (quality, ratio)
    assert Encoding("srgb8").compression_variance(t) is None


def _blur(n):
    """A 3x3 binomial blur of a noise field (edges reflected), as demosaicing or resampling leave it."""
    k = np.array([1.0, 2.0, 1.0]) / 4
    p = np.pad(n, ((1, 1), (1, 1), (0, 0)), mode="reflect")
    rows = k[0] * p[:, :-2] + k[1] * p[:, 1:-1] + k[2] * p[:, 2:]
    return k[0] * rows[:-2] + k[1] * rows[1:-1] + k[2] * rows[2:]


def test_stored_and_correlated_targets_are_explained(tmp_path):
    """Targets from elsewhere, of the right model: 8- and 16-bit PNG, half-float EXR and RGBE round
    trips of a render, and 1% noise blurred (3x3 binomial) or constant over 2x2 blocks. Each
    is explained and recovered to within its storage or noise; white noise reads as before.
    Before the storage floor and the box-noise estimate, at this size (40x40): RGBE 2.16,
    blurred 140, binned 22 (flagged); PNG and EXR 0.95-1.07 (2.18 for a PNG at 256^2); a JPEG
    (quality 95) 4-5 at 64^2. An RGB target fitted gray is flagged through JPEG too."""
    scene, truth, target = case_problem(SPHERE)
    t = np.asarray(target)
    peak = float(t.max())
    files = {".png": dict(), "16.png": dict(bits=16), ".exr": dict(bits=16), ".hdr": dict(), ".jpg": dict()}
    for name, kw in files.items():
        path = dp.write_image(tmp_path / ("t" + name), t, **kw)
        r = fitting.fit(str(path), scene, model="gray")
        assert r.success and r.explained, (name, r.message)
        assert r.structure < 0.5, (name, r.structure)  # measured 0.09-0.18 (JPEG 0.16, floored by its compression)
        assert max(relative_errors(r.params, case_truth(SPHERE)).values()) < 0.05, name
    rgb = Case("sphere.obj", "phong", "phong", "rgb", "two-coloured")
    rgb_scene, _, rgb_target = case_problem(rgb)
    gray = fitting.fit(str(dp.write_image(tmp_path / "rgb.jpg", np.asarray(rgb_target))), rgb_scene, model="gray")
    assert gray.explained is False and gray.structure > 20, gray.structure  # measured 54
    rng = np.random.default_rng(3)
    noise = 0.01 * peak * rng.standard_normal(t.shape)
    h, w, _ = t.shape
    binned = np.repeat(np.repeat(noise[::2, ::2], 2, 0), 2, 1)[:h, :w]
    for name, n in (("white", noise), ("blurred", _blur(noise)), ("binned", binned)):
        r = fitting.fit(t + n, scene, model="gray")
        assert r.success and r.explained, (name, r.message)
        assert r.structure < 1.5, (name, r.structure)
        assert (r.noise_correlation > 5) == (name != "white"), (name, r.noise_correlation)


def test_varpro_fits_the_diffuse_model():
    """varpro on a model without h: the answer is (ra, rd) alone (it once came back with a
    spurious h, and the diagnostics failed on the shapes). A matte least-squares fit, lm's or
    varpro's, is solved exactly (`fitting._fit._exact`): it equals NumPy's least squares on the
    ambient and diffuse images rendered alone (both coefficients positive: no bound active)."""
    scene, _, _ = case_problem(SPHERE)
    truth = dict(ra=0.25, rd=0.6)
    target = np.asarray(dp.render(scene, dp.Material(rs=0.0, h=1.0, **truth)))
    r = fitting.fit(target, scene, model="diffuse", solver="varpro")
    assert r.success and r.names == ("ra", "rd"), r.message
    assert max(relative_errors(r.params, truth).values()) <= 1e-10
    sigma = 0.01 * float(np.max(target))
    noisy = _noisy(target, sigma, 3)
    r = fitting.fit(noisy, scene, model="diffuse", solver="varpro")
    assert r.success, r.message
    for name, value in truth.items():
        assert abs(r.params[name] - value) <= 3 * r.stderr[name], (name, r.params[name], value, r.stderr[name])
    lm = fitting.fit(noisy, scene, model="diffuse")
    assert all(r.params[n] == pytest.approx(lm.params[n], rel=1e-8) for n in truth), (r.params, lm.params)
    covered = np.asarray(dp.rasterize(scene).mask)
    columns = [np.asarray(dp.render(scene, dp.Material(ra=a, rd=d, rs=0.0, h=1.0)))[covered].ravel() for a, d in ((1, 0), (0, 1))]
    reference = np.linalg.lstsq(np.stack(columns, 1), noisy[covered].ravel(), rcond=None)[0]
    assert r.params["ra"] == pytest.approx(reference[0], rel=1e-9) and r.params["rd"] == pytest.approx(reference[1], rel=1e-9)
    # A float32 problem (scene and target): the NNLS of the normal equations alone is 1.7e-4 off here;
    # the exact fit refines it from the residuals (measured: 7.2e-7).
    to32 = lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
    scene32, colour = jax.tree.map(to32, scene), dict(ra=(0.25, 0.2, 0.15), rd=(0.6, 0.45, 0.3))
    single = np.asarray(dp.render(scene32, jax.tree.map(to32, dp.Material(rs=0.0, h=1.0, **colour))))
    r32 = fitting.fit(single, scene32, model="rgb-diffuse")
    worst = max(abs(r32.params[f"{k}_{c}"] - v[i]) / v[i] for k, v in colour.items() for i, c in enumerate("rgb"))
    assert single.dtype == np.float32 and r32.success and worst < 2e-6, (worst, r32.message)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_losses_resist_outliers(loss):
    scene, truth, target = case_problem(SPHERE)
    t = _noisy(target, 0.002, 1)
    covered = np.argwhere(np.asarray(dp.rasterize(scene).mask))
    rng = np.random.default_rng(5)
    for i, j in covered[rng.choice(len(covered), len(covered) // 20, replace=False)]:
        t[i, j] = 3.0  # specks far brighter than anything the material makes
    l2 = max(relative_errors(fitting.fit(t, scene, model="gray").params, case_truth(SPHERE)).values())
    fitted = fitting.fit(t, scene, loss=loss, model="gray")
    robust = max(relative_errors(fitted.params, case_truth(SPHERE)).values())
    assert robust < 0.05 and robust < l2 / 20
    # A minimum of the robust loss (its own gradient zero), not of least squares.
    assert fitted.success or "stopped away" not in fitted.message, fitted.message


def test_throw_and_failure_reporting():
    scene, truth, target = case_problem(SPHERE)
    r = fitting.fit(target, scene, max_steps=1, init=dp.Material(0.01, 0.01, 0.01, 500.0), model="gray")
    assert not r.success and "maximum number of steps" in r.message
    with pytest.raises(fitting.FitError, match="maximum number of steps"):
        fitting.fit(target, scene, max_steps=1, init=dp.Material(0.01, 0.01, 0.01, 500.0), throw=True, model="gray")


def test_verbose_prints_one_line_per_step(capsys):
    scene, truth, target = case_problem(SPHERE)
    r = fitting.fit(target, scene, verbose=True, solver="dogleg", model="gray")
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("step")]
    assert len(lines) >= r.num_steps >= 1
    assert "h=" in lines[-1] and "loss" in lines[-1]


def test_result_to_json_and_images():
    import dataclasses
    import json
    import pickle

    scene, truth, target = case_problem(SPHERE)
    r = fitting.fit(target, scene, model="gray")
    d = json.loads(r.to_json())
    public = {f.name for f in dataclasses.fields(r) if not f.name.startswith("_")}
    assert set(d) == public | {"names"}  # every field, from the dataclass itself
    assert d["success"] and d["names"] == ["ra", "rd", "rs", "h"] and d["material"]["h"] == pytest.approx(25.0)
    assert d["explained"] is True and d["structure"] is not None and d["noise_sigma"] > 0
    (res,) = r.residual_images()
    assert np.nanmax(np.abs(res)) < 1e-9
    assert np.isnan(res[0, 0, 0])  # background does not count
    assert "h = 25" in r.summary() and "structure" in r.summary()
    # What comes back from a worker: the fitted values and the pixels that counted, not the terms.
    back = pickle.loads(pickle.dumps(r))
    np.testing.assert_array_equal(back.images()[0], r.images()[0])
    assert len(pickle.dumps(r)) < 4 * np.asarray(target).nbytes


def test_gouraud_model_is_predicted_at_pixels_exactly():
    from fitting._problem import build_problem

    case = Case("sphere.obj", "gouraud", "phong", "gray", "one-white")
    scene, truth, target = case_problem(case)
    p = build_problem(target, scene, shading="gouraud", specular="phong", interpolation="perspective",
                      two_sided=False, mask=None, weights=None)
    theta = jnp.asarray(get_model("gray").theta_from_material(truth))
    rows = predict(get_model("gray"), p.terms, theta)[: p.views[0].pixels.size]
    np.testing.assert_allclose(rows, np.asarray(target).reshape(-1, 3)[p.views[0].pixels], rtol=1e-12)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(model="glossy"), "model"),
        (dict(solver="newton"), "solver"),
        (dict(loss="l1"), "loss"),
        (dict(init=dict(ra=-1.0, rd=0.1, rs=0.1, h=2.0)), "ra"),
        (dict(init=dict(ra=0.1, rd=0.1, rs=0.1, h=0.5)), "h must"),
        (dict(mask=np.ones((5, 5))), r"mask 0 \(array\) has shape"),
        (dict(mask=np.zeros((40, 40))), "no covered"),
        (dict(solver="varpro", loss="huber"), "varpro"),
    ],
)
def test_bad_fit_arguments(kwargs, match):
    scene, truth, target = case_problem(SPHERE)
    with pytest.raises(dp.DiffPhongError, match=match):
        fitting.fit(target, scene, **kwargs)


def test_bad_targets_and_scenes():
    scene, truth, target = case_problem(SPHERE)
    with pytest.raises(fitting.FitError, match="40x40"):
        fitting.fit(np.zeros((30, 40, 3)) + 0.5, scene, model="gray")
    with pytest.raises(fitting.FitError, match="2 target"):
        fitting.fit([target, target], [scene, scene, scene], model="gray")
    with pytest.raises(fitting.FitError, match="zero"):
        fitting.fit(np.zeros((40, 40, 3)), scene, model="gray")
    with pytest.raises(fitting.FitError, match="constant"):
        fitting.fit(np.full((40, 40, 3), 0.5), scene, model="gray")
    away = dp.Scene(scene.mesh, dp.Camera.look_at((0, 0, 3), (0, 0, 6), width=40, height=40), scene.lights, scene.ambient)
    with pytest.raises(fitting.FitError, match="covers no pixel"):
        fitting.fit(target, away, model="gray")


def test_errors_name_the_targets_file_or_index(tmp_path):
    """A target or mask given as a path is named by it, an array by its index (README: errors name the file)."""
    scene, truth, target = case_problem(SPHERE)  # 40x40
    small = dp.write_image(tmp_path / "small.exr", np.full((30, 40, 3), 0.5))
    with pytest.raises(fitting.FitError, match=f"^target {re.escape(str(small))} is 40x30 but its camera renders 40x40$"):
        fitting.fit(small, scene, model="gray")
    with pytest.raises(fitting.FitError, match=r"^target 1 \(array\) is 40x30"):
        fitting.fit([target, np.full((30, 40, 3), 0.5)], [scene, scene], model="gray")
    with pytest.raises(fitting.FitError, match=r"^target 0 \(array\) must be an \(H, W, 3\)"):
        fitting.fit(np.zeros((40, 40, 4)), scene, model="gray")
    zeros = dp.write_image(tmp_path / "zeros.exr", np.zeros((40, 40, 3)))
    path = dp.write_image(tmp_path / "target.exr", np.asarray(target))
    with pytest.raises(fitting.FitError, match=f"^target {re.escape(str(path))}: mask {re.escape(str(zeros))} leaves no covered"):
        fitting.fit(path, scene, model="gray", mask=zeros)
    with pytest.raises(fitting.FitError, match=r"^target 1 \(array\): mask 1 \(array\) and weights 1 \(array\) leave"):
        fitting.fit([target, target], scene, model="gray", mask=[np.ones((40, 40)), np.zeros((40, 40))],
                    weights=np.ones((40, 40)))
    with pytest.raises(fitting.FitError, match=f"^mask {re.escape(str(small))} has shape \\(30, 40\\)"):
        fitting.fit(target, scene, model="gray", mask=small)
    with pytest.raises(fitting.FitError, match=r"^weights 0 \(array\) must be finite"):
        fitting.fit(target, scene, model="gray", weights=-np.ones((40, 40)))


def test_reparametrisation_is_stable_and_inverts_exactly():
    from fitting._model import from_physical, softplus_inverse, to_physical

    model = get_model("gray")
    theta = jnp.array([0.0, 1e-6, 3.0, 1000.0])  # 0 is floored at 1e-8 (softplus^-1(0) = -inf)
    y = from_physical(model, theta)
    assert np.all(np.isfinite(np.asarray(y)))
    np.testing.assert_allclose(to_physical(model, y)[1:], theta[1:], rtol=1e-12)
    assert float(softplus_inverse(999.0)) == pytest.approx(999.0, rel=1e-15)
    scene, truth, target = case_problem(SPHERE)
    r = fitting.fit(target, scene, init=dp.Material(0.5, 0.5, 0.5, 1000.0), model="gray")
    assert r.success and max(relative_errors(r.params, case_truth(SPHERE)).values()) <= 1e-6


def test_default_model_is_auto(monkeypatch):
    grids = []
    original = fit_module._start

    def start(name, problem, h=None):  # a start without h is the start grid
        if h is None:
            grids.append(name)
        return original(name, problem, h)

    monkeypatch.setattr(fit_module, "_start", start)
    scene, truth, target = case_problem(SPHERE)
    r = fitting.fit(target, scene)
    assert r.options["selected_by"] == "BIC" and len(r.candidates) == 5 and r.model == "gray"
    assert r.success and max(relative_errors(r.params, case_truth(SPHERE)).values()) <= 1e-10
    # The rungs above gray start from the rung below's h, and the two without h are solved
    # exactly (one NNLS, no start): only gray runs the start grid.
    assert grids == ["gray"]


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_misfits_are_flagged(noise):
    """The key misfits of benchmarks/verdict_calibration.py: success=False, what to try, and the statistic."""
    rgb = Case("sphere.obj", "phong", "phong", "rgb", "two-coloured")
    scene, truth, target = case_problem(rgb)
    t = _noisy(target, noise * float(np.max(target)), 0)
    gray = fitting.fit(t, scene, model="gray")
    assert not gray.success and gray.explained is False and "model='auto'" in gray.message
    assert gray.structure > 10 * 2.0 and gray.to_dict()["explained"] is False
    right = fitting.fit(t, scene, model="rgb")
    assert right.success and right.explained and right.structure < 1.2
    pos = np.asarray(scene.lights.position).copy()
    pos[0] += 0.5  # the fit's scene has its key light 0.5 away from the target's
    moved = dp.Scene(scene.mesh, scene.camera, dp.PointLights(pos, scene.lights.intensity), scene.ambient)
    wrong = fitting.fit(_noisy(dp.render(moved, truth), noise * float(np.max(target)), 0), scene, model="rgb")
    assert not wrong.success and "check the scene" in wrong.message
    if noise == 0.0:  # at 1% noise on 40x40 pixels this misfit is within the statistic's reach only noise-free
        blinn = fitting.fit(t, scene, model="rgb", specular="blinn")
        assert not blinn.success and "specular='auto'" in blinn.message


@pytest.mark.parametrize("n", [1, 2, 4, 10])
def test_spd_solve_matches_numpy(n):
    from fitting._linear import spd_solve

    rng = np.random.default_rng(n)
    m = rng.standard_normal((20, 3 * n, n))
    a, b = np.einsum("bki,bkj->bij", m, m), rng.standard_normal((20, n))
    x = np.asarray(jax.jit(spd_solve)(a, b))
    np.testing.assert_allclose(x, np.linalg.solve(a, b[..., None])[..., 0], rtol=1e-11, atol=1e-13)
    # Not positive definite: no finite answer, so NNLS counts the subset infeasible.
    assert not np.all(np.isfinite(np.asarray(spd_solve(-a[:1], b[:1]))))


def test_solver_instance_is_used_as_given():
    scene, truth, target = case_problem(SPHERE)
    given = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12)
    r = fitting.fit(target, scene, model="gray", solver=given)
    assert r.success and r.solver == "LevenbergMarquardt"
    assert max(relative_errors(r.params, case_truth(SPHERE)).values()) <= 1e-8
    with pytest.raises(dp.OptionError, match="'lm', 'optimistix-lm', 'dogleg'"):
        fitting.fit(target, scene, model="gray", solver=object())
    with pytest.raises(dp.OptionError, match="rtol"):
        fitting.fit(target, scene, model="gray", solver=given, rtol=1e-6)


def test_render_options_value_and_conflicting_keywords():
    from fitting._fit import _render_options

    scene, truth, target = case_problem(SPHERE)
    options = dp.RenderOptions(specular="phong")
    a = fitting.fit(target, scene, options, model="gray")
    b = fitting.fit(target, scene, model="gray", specular="phong")
    assert a.params == b.params and a.options["specular"] == "phong"
    with pytest.raises(dp.OptionError, match="shading='gouraud' conflicts with options.shading='phong'"):
        fitting.fit(target, scene, options, shading="gouraud")
    with pytest.raises(dp.OptionError, match="options must be"):
        fitting.fit(target, scene, "phong")
    # "auto" (the fitter's own value) replaces that field; agreeing keywords are fine.
    assert _render_options(options, shading="auto", specular="phong", interpolation=None, two_sided=None,
                           shadows=None) == ("auto", "phong", "perspective", False, False)
    assert _render_options(None, shading=None, specular=None, interpolation=None, two_sided=None,
                           shadows=True)[-1] is True
    with pytest.raises(dp.OptionError, match="unknown shading 'glossy'; valid: .*'auto'"):
        _render_options(None, shading="glossy", specular=None, interpolation=None, two_sided=None)


def test_compiled_solves_are_kept_in_a_bounded_cache():
    assert isinstance(fit_module._COMPILED, fit_module._LRU) and fit_module._COMPILED.maxsize >= 16
    cache = fit_module._LRU(2)
    cache["a"], cache["b"] = 1, 2
    assert cache["a"] == 1  # used: now the most recent
    cache["c"] = 3
    assert list(cache) == ["a", "c"]
    assert cache.lookup("a") == 1 and cache.lookup("b") is None and cache.lookup("b", 0) == 0
    cache["d"] = 4  # "a" was looked up after "c": "c" goes
    assert list(cache) == ["a", "d"]


def test_coefficients_outside_the_models_range_are_named():
    """`in_range`: a coefficient times its term's largest light (ra: the ambient Ia; rd, rs: the brightest
    Ii of any view, per channel) may reach 100 times the target's peak, no more."""
    from types import SimpleNamespace

    from fitting._result import in_range

    def view(ambient, intensity, attenuation=(1.0, 0.0, 0.0)):
        m = len(intensity)
        lights = SimpleNamespace(intensity=np.asarray(intensity), position=np.tile([[0.0, 0.0, 2.0]], (m, 1)),
                                 attenuation=np.tile(attenuation, (m, 1)))
        mesh = SimpleNamespace(vertices=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
        return SimpleNamespace(scene=SimpleNamespace(ambient=np.asarray(ambient), lights=lights, mesh=mesh))

    problem = SimpleNamespace(peak=0.8, views=[view([0.1] * 3, [[1.0, 0.2, 0.2], [0.3, 0.3, 0.3]])])
    gray = get_model("gray")
    assert in_range(np.array([0.2, 0.5, 80.0, 30.0]), gray, problem) == ""  # rs: 80 * 1.0 / 0.8 = 100, the limit
    assert in_range(np.array([0.2, 0.5, 0.5, 1e4]), gray, problem) == ""  # h's range ends at 1e4
    message = in_range(np.array([0.2, 0.5, 81.0, 30.0]), gray, problem)
    assert message.startswith("rs = 81 is outside the model's range: lit head-on by the brightest light it would be"
                              " 101 times the target's peak (at most 100)") and "model='diffuse'" in message
    assert in_range(np.array([900.0, 0.5, 0.5, 30.0]), gray, problem).startswith("ra = 900 is outside")  # 0.1 * 900 / 0.8
    rgb = get_model("rgb")  # ra_rgb, rd_rgb, rs_rgb, h
    theta = np.array([0.1, 0.1, 0.1, 50.0, 300.0, 0.5, 0.5, 0.5, 0.5, 30.0])  # rd_g: 300 * 0.3 / 0.8 = 112.5
    assert in_range(theta, rgb, problem).startswith("rd_g = 300 is outside the model's range: lit head-on by the"
                                                    " brightest light it would be 112 times")
    theta[4] = 260.0  # 97.5 in that view; a second, greener view's light makes it 260 * 0.5 / 0.8 = 162.5
    assert in_range(theta, rgb, problem) == ""
    problem.views.append(view([0.1] * 3, [[0.1, 0.5, 0.1]]))
    assert "it would be 162 times" in in_range(theta, rgb, problem)
    # With falloff, the light that reaches the mesh: inverse square from 2 away (its nearest vertex) is 1/4.
    far = SimpleNamespace(peak=0.8, views=[view([0.1] * 3, [[1.0, 0.2, 0.2], [0.3, 0.3, 0.3]], (0.0, 0.0, 1.0))])
    assert in_range(np.array([0.2, 0.5, 320.0, 30.0]), gray, far) == ""  # 320 * 1.0 / 4 / 0.8 = 100
    assert "it would be 101 times" in in_range(np.array([0.2, 0.5, 324.0, 30.0]), gray, far)


def test_a_run_away_h_is_never_a_success_even_when_unidentifiable():
    """The range rule (`fitting._result.in_range`) on a solve that ran off to h = 3.3e5, rs = 6.1e83 on
    a specular-free target (what `starts=8` once returned as a success): whatever the identifiability
    rules say of h there, the answer is outside the model's range, naming the fix."""
    from fitting._result import in_range

    message = in_range(np.array([0.2, 0.5, 6.1e83, 3.3e5]), get_model("gray"), problem=None)
    assert message.startswith("h diverged to 3.3e+05, outside the model's range [1, 10000]") and "model='diffuse'" in message


def _specular_free(seed: int, size: int = 64):
    """The issue's run-away scenes: the bundled sphere, camera at distance 3 at a random azimuth and an
    elevation of 0.1-0.7 rad, two lights at the eye plus N(0, 1.2) offsets, ra ~ U(0.1, 0.4),
    rd ~ U(0.3, 0.8), rs = 0, 1% noise."""
    rng = np.random.default_rng(seed)
    theta, phi = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.7)
    eye = 3.0 * np.array([np.cos(phi) * np.sin(theta), np.sin(phi), np.cos(phi) * np.cos(theta)])
    camera = dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=45.0, width=size, height=size)
    lights = dp.PointLights(np.array([eye + rng.normal(0, 1.2, 3) for _ in range(2)]),
                            np.array([rng.uniform(0.5, 1.0, 3), rng.uniform(0.2, 0.5, 3)]))
    scene = dp.Scene(dp.load_mesh(DATA / "sphere.obj"), camera, lights, rng.uniform(0.05, 0.2))
    target = np.asarray(dp.render(scene, dp.Material(rng.uniform(0.1, 0.4), rng.uniform(0.3, 0.8), 0.0, 1.0)))
    return scene, target + 0.01 * target.max() * rng.standard_normal(target.shape)


@pytest.mark.parametrize("seed", [52, 60, 69, 154])
def test_specular_free_targets_are_never_a_success_with_absurd_parameters(seed):
    """Seeds whose default fit runs off (h 3e4-8e4, rs up to 1e10, found over 200 seeds): with more starts
    or steps, a success has h <= 1e4 and rs <= 1 (the truth is rs = 0), and an rs ~ 0 h is flagged."""
    scene, target = _specular_free(seed)
    for options in (dict(starts=8), dict(max_steps=2000)):
        r = fitting.fit(target, scene, model="gray", **options)
        assert np.all(np.isfinite(list(r.params.values())))
        if r.success:
            assert 1 <= r.params["h"] <= 1e4 and r.params["rs"] <= 1, (options, r.params)
            assert not r.identifiable["h"] and r.reasons["h"].startswith("rs ~ 0"), (options, r.reasons)
        else:
            assert "h diverged" in r.message or "maximum number of steps" in r.message or "outside" in r.message, r.message


def test_partial_pixels_cover_every_footprint_that_crosses_a_silhouette():
    """`fitting._problem.partial_pixels` against the footprints themselves: an 8x8 grid of point
    samples a pixel (the camera at 8x the size) marks a pixel partial when its samples reach the
    background or span a depth range of more than 5% (an occluding edge; the torus occludes
    itself). Every such pixel of the sphere and the cylinder is flagged (of the torus, all but a
    few whose depth changes fast inside the pixel without an edge: 4 of 109 measured), and
    the flagged ring is at most 2.5 times the partial footprints (a ring 2-3 pixels wide)."""
    from fitting._problem import partial_pixels

    k, size, args = 8, 40, ((0.6, 1.0, 2.8), (0.0, 0.0, 0.0))
    light = dp.PointLights([[2.0, 2.0, 3.0]], [1.0])
    for name, missed_at_most in (("sphere", 0), ("cylinder", 0), ("torus", 10)):
        mesh = dp.load_mesh(f"{DATA}/{name}.obj", crease_angle=30).normalized()
        coarse = dp.rasterize(dp.Scene(mesh, dp.Camera.look_at(*args, fov_y=50, width=size, height=size), light))
        fine = dp.rasterize(dp.Scene(mesh, dp.Camera.look_at(*args, fov_y=50, width=k * size, height=k * size), light))
        z = np.asarray(fine.depth).reshape(size, k, size, k).transpose(0, 2, 1, 3).reshape(size, size, k * k)
        covered = np.asarray(coarse.mask)
        lo, hi = np.min(z, -1), np.max(np.where(np.isfinite(z), z, -np.inf), -1)
        with np.errstate(invalid="ignore"):
            spread = np.where(np.isfinite(lo), (hi - lo) / lo, 0.0)
        truth = covered & (np.any(~np.isfinite(z), -1) | (spread > 0.05))
        got = partial_pixels(np.asarray(coarse.depth))
        assert not np.any(got & ~covered), name
        assert np.sum(truth & ~got) <= missed_at_most, (name, np.sum(truth & ~got))
        assert np.sum(got) <= 2.5 * np.sum(truth), (name, got.sum(), truth.sum())  # measured 1.7-2.1x


def test_pixels_across_a_crease_are_left_out_of_an_antialiased_target():
    """A cylinder's rim is a crease: an antialiased target averages the pixels across it over
    the cap's shading and the side's. `fitting._problem.crease_pixels` against the footprints
    (8x8 point samples a pixel, as above): every covered pixel whose samples hold both a cap face
    and a side face is marked by it or by `partial_pixels` (measured: all of 12, 26 and 20 from
    three eyes; the crease rule alone misses 7, 0 and 2, pixels within 2 of the silhouette), and it
    marks at most 2.5 times those (measured 0.8-2.3x). The sphere has no crease: nothing marked.
    A matte target supersampled 4x4 (`render(samples=4)`) from the second eye, fitted with the
    defaults: explained, ra to 0.43% and rd to 5e-5 (measured); before the crease rule it was
    flagged (structure 2.8e8, systematic 9.4e-3 of the peak) with ra 16% off."""
    from fitting._problem import crease_pixels, partial_pixels

    k, size, light = 8, 48, dp.PointLights([[2.0, 2.0, 3.0]], [1.0])
    sphere = dp.load_mesh(f"{DATA}/sphere.obj")
    flat = np.zeros((2, 2), np.int32)
    assert not crease_pixels(flat, np.asarray(sphere.faces), np.asarray(sphere.source_vertex)).any()
    mesh = dp.load_mesh(f"{DATA}/cylinder.obj", crease_angle=30).normalized()
    v, f, source = np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.source_vertex)
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    cap = np.abs(normal[:, 1]) > 0.9 * np.linalg.norm(normal, axis=1)  # its axis is y
    eyes = ((0.6, 1.0, 2.8), (0.3, 1.6, 2.4), (1.2, -1.0, 2.5))

    def scene(eye, n):
        return dp.Scene(mesh, dp.Camera.look_at(eye, (0.0, 0.0, 0.0), fov_y=50, width=n, height=n), light, 0.2)

    for eye in eyes:
        coarse, fine = dp.rasterize(scene(eye, size)), dp.rasterize(scene(eye, k * size))
        ids = np.asarray(fine.face_id).reshape(size, k, size, k).transpose(0, 2, 1, 3).reshape(size, size, k * k)
        on_cap = cap[np.maximum(ids, 0)]
        truth = np.all(ids >= 0, -1) & np.any(on_cap, -1) & np.any(~on_cap, -1)
        got = crease_pixels(np.asarray(coarse.face_id), f, source)
        assert truth.sum() >= 10 and not np.any(truth & ~got & ~partial_pixels(np.asarray(coarse.depth))), eye
        assert got.sum() <= 2.5 * truth.sum(), (eye, got.sum(), truth.sum())
    matte = dict(ra=0.25, rd=0.6)
    target = np.asarray(dp.render(scene(eyes[1], size), dp.Material(rs=0.0, **matte), samples=4))
    r = fitting.fit(target, scene(eyes[1], size), model="diffuse")
    assert r.success and r.explained, r.message
    errors = relative_errors(r.params, matte)
    assert errors["ra"] < 1e-2 and errors["rd"] < 2e-4, errors


def test_terminator_pixels_are_those_a_shadow_ray_from_the_face_itself_darkens():
    """`fitting._problem.terminator_pixels` against a plain ray test: on a convex icosphere, a face
    is marked where a segment from its centroid to a light crosses another face of the mesh (a
    renderer tracing shadow rays from the face itself darkens it: Mitsuba 3) while one of its
    vertex normals faces that light (the model lights it). Both lights of the scene; pixels are
    the visible faces' (here 430 of the 2,064 covered: a coarse mesh's terminator band is wide)."""
    from fitting._problem import terminator_pixels

    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=2)
    mesh = dp.Mesh(ico.vertices, ico.faces)
    lights = dp.PointLights([[3.0, 1.0, 2.0], [-2.0, 2.5, 1.0]], [0.6, 0.3])
    scene = dp.Scene(mesh, dp.Camera.look_at((0.5, 0.8, 3.0), (0.0, 0.0, 0.0), fov_y=45, width=64, height=64), lights, 0.1)
    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
    n = np.asarray(mesh.vertex_normals, np.float64)[f]
    centroid = v[f].mean(axis=1)
    marked = np.zeros(len(f), bool)
    for light in np.asarray(lights.position, np.float64):  # a segment from the centroid to the light crosses another face
        shadowed = blocked_by_hand(centroid, np.arange(len(f)), light, v, f, offset=1e-9)
        marked |= shadowed & np.any(np.einsum("fkc,fc->fk", n, light - centroid) > 0, axis=1)
    face_id = np.asarray(dp.rasterize(scene).face_id)
    want = (face_id >= 0) & marked[np.maximum(face_id, 0)]
    assert want.sum() > 0 and np.array_equal(terminator_pixels(face_id, scene), want), (want.sum(),)


def test_a_sparse_exact_bleed_on_a_one_valued_background_is_antialiasing():
    """`fitting._problem.bleeds` on a background of one exact value (noise-free): a near ring that
    holds the object in a few of its pixels only (a silhouette lit along a short arc, as Mitsuba's
    renders at 40² left it: 16-35 of ~100 pixels, the means' test missed 7 of 60) is a bleed; a
    ring equal to the background (every point-sampled render: ours, OpenGL's) or one off in fewer
    than 8 pixels (a rasterization rule's sliver) is not."""
    from fitting._problem import background_rings, bleeds

    yy, xx = np.mgrid[:40, :40]
    covered = (yy - 20) ** 2 + (xx - 20) ** 2 < 12**2
    ring, far, _ = background_rings(covered)
    target = np.zeros((40, 40, 3))
    target[covered] = 0.5
    assert not bleeds(target, covered)
    flat = target.reshape(-1, 3)  # one arc of the near ring, its values falling off fast (one bright, many faint)
    flat[ring[:16]] = (0.3 * 0.5 ** np.arange(16))[:, None]
    old_rule = abs(flat[ring].mean()) > 4.0 * np.sqrt(flat[ring].var() / len(ring))  # the means' test alone
    assert not old_rule and bleeds(target, covered)
    flat[ring[7:16]] = 0.0  # 7 pixels off: a sliver
    assert not bleeds(target, covered)


def test_correlated_background_noise_is_not_a_bleed():
    """`bleeds` compares the two background rings' means; blurred or binned noise has fewer
    independent pixels than the rings hold, so the standard error of their difference is the one
    `mean_difference_spread` sums from the background's own autocovariance. Against Monte Carlo
    (300 draws of 3x3-blurred noise round a disc): within 15% of the spread of the difference
    (measured 1.6%; the independent-pixel one is 1.8x too small). The calibration's point-sampled scenes with 1% blurred
    noise read as antialiased in 14 of 200 with that one, binned in 8 (and were then fitted without
    their silhouettes); here 40 seeds of each on the catalog sphere read as none, while the same
    blurred noise on an antialiased render (`samples=4`) is still a bleed in at least 36 of 40 (measured 40)."""
    from benchmarks.verdict_calibration import _binned, _blur
    from fitting._problem import background_rings, bleeds, mean_difference_spread

    yy, xx = np.mgrid[:64, :64]
    disc = (yy - 32) ** 2 + (xx - 30) ** 2 < 14**2
    ring, far, band = background_rings(disc)
    rng = np.random.default_rng(0)
    draws = [_blur(rng.standard_normal((64, 64, 3))) for _ in range(300)]
    flat = [d.reshape(-1, 3) for d in draws]
    actual = np.std([f[ring].mean(0) - f[far].mean(0) for f in flat])
    estimated = np.median([mean_difference_spread(d, disc.shape, band, ring, far) for d in draws])
    independent = np.median([np.sqrt(f[ring].var(0) / len(ring) + f[far].var(0) / len(far)) for f in flat])
    assert abs(estimated / actual - 1) < 0.15 and actual / independent > 1.4, (estimated, actual, independent)
    scene, truth, target = case_problem(SPHERE)
    covered = np.asarray(dp.rasterize(scene).mask)
    smooth = np.asarray(dp.render(scene, truth, samples=4), np.float64)
    sigma = 0.01 * float(np.max(target))
    point = [bleeds(np.asarray(target) + sigma * noise(np.random.default_rng(seed), target.shape), covered)
             for seed in range(40) for noise in (lambda g, s: _blur(g.standard_normal(s)), _binned)]
    aa = [bleeds(smooth + sigma * _blur(np.random.default_rng(seed).standard_normal(smooth.shape)), covered)
          for seed in range(40)]
    assert not any(point) and sum(aa) >= 36, (sum(point), sum(aa))


def test_edge_pixels_are_left_out_of_an_antialiased_target():
    """`edges="exclude"` counts no partial pixel nor a terminator face's (`masked_edges` of them), `"keep"` every covered
    one, and the default `"auto"` keeps them in a point-sampled target (ours: the background next
    to the silhouette is the far background, zero or noise) and leaves them out of an antialiased
    one (`render(samples=4)`: the object bleeds into its background ring). The antialiased matte
    target: inside the silhouette its area means differ from the point-sampled model by the
    shading's curvature (2.1e-4 of the peak on this 30-pixel sphere, over the default tolerance:
    so 1e-3 here); with its edges left out it is explained and (ra, rd) recovered to 2e-3, with
    them kept the partial pixels leave 1.3e-2 of the peak and ra 27% off."""
    from fitting._problem import bleeds, partial_pixels, terminator_pixels

    scene, truth, target = case_problem(SPHERE)
    frags = dp.rasterize(scene)
    covered, partial = np.asarray(frags.mask), partial_pixels(np.asarray(frags.depth))
    partial = partial | terminator_pixels(np.asarray(frags.face_id), scene)  # the terminator's faces are left out too
    out = fitting.fit(target, scene, model="gray", edges="exclude")
    kept = fitting.fit(target, scene, model="gray", edges="keep")
    auto = fitting.fit(_noisy(target, 0.01 * float(np.max(target)), 0), scene, model="gray")
    assert out.masked_edges == partial.sum() and out.num_residuals == 3 * (covered.sum() - partial.sum())
    assert kept.masked_edges == 0 and kept.num_residuals == 3 * covered.sum()
    assert auto.masked_edges == 0 and out.success and kept.success and auto.success
    matte = dict(ra=0.25, rd=0.6)
    smooth = np.asarray(dp.render(scene, dp.Material(rs=0.0, **matte), samples=4))
    assert bleeds(smooth, covered) and not bleeds(np.asarray(target), covered)
    aa = fitting.fit(smooth, scene, model="diffuse", tolerance=1e-3)
    assert aa.masked_edges == partial.sum() and aa.success and aa.explained and aa.systematic < 5e-4, aa.message
    assert max(relative_errors(aa.params, matte).values()) < 5e-3, aa.params
    edged = fitting.fit(smooth, scene, model="diffuse", edges="keep", tolerance=1e-3)
    assert edged.explained is False and edged.systematic > 5e-3 and relative_errors(edged.params, matte)["ra"] > 0.1
    with pytest.raises(dp.OptionError, match="edges"):
        fitting.fit(target, scene, model="gray", edges="drop")


def test_rim_pixels_another_renderer_left_uncovered_are_left_out():
    """A point-sampled target whose rasterizer left two of our covered rim pixels as background (as
    OpenGL's does at 256²: `benchmarks lights`): `edges="auto"` leaves out exactly those two (the
    background is one exact value, and they hold it) and recovers the truth as from the clean
    target (measured 2.4e-12); `"keep"` fits them: 5.4% off and not explained. With noise on the
    background the rule is off."""
    from fitting._problem import rim_as_background

    scene, truth, target = case_problem(SPHERE)
    covered = np.asarray(dp.rasterize(scene).mask)
    pad = np.pad(covered, 1)
    rim = np.argwhere(covered & ~(pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]))
    holed = np.array(target)
    for y, x in rim[[0, len(rim) // 2]]:
        holed[y, x] = 0.0
    auto = fitting.fit(holed, scene, model="gray")
    kept = fitting.fit(holed, scene, model="gray", edges="keep")
    assert auto.masked_edges == 2 and auto.num_residuals == 3 * (covered.sum() - 2) and auto.success
    assert max(relative_errors(auto.params, case_truth(SPHERE)).values()) < 1e-10, auto.params
    assert max(relative_errors(kept.params, case_truth(SPHERE)).values()) > 1e-2 and not kept.success, kept.params
    assert not rim_as_background(_noisy(holed, 1e-3, 0), covered).any()


def _crease_on_a_pixel_column(shading="phong"):
    """A unit cube turned 45 degrees about y, seen head-on by an orthographic 41x41 camera: its
    front crease projects to x = 20.5 pixels, the centres of column 20 (rows 10-30 covered); lit
    from the left, so the faces either side of it differ by most of the peak."""
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    c = np.sqrt(0.5)
    turned = np.asarray(box.vertices) @ np.array([[c, 0.0, -c], [0.0, 1.0, 0.0], [c, 0.0, c]])
    mesh = dp.Mesh(turned, np.asarray(box.faces), crease_angle=30)
    camera = dp.Camera.orthographic((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), ortho_height=2.0, width=41, height=41)
    return dp.Scene(mesh, camera, dp.PointLights([[-3.0, 0.5, 2.0]], [1.0]), 0.3)


def test_pixels_a_rasterizer_may_give_another_surface_are_left_out_of_a_point_sampled_target():
    """A point-sampled renderer whose vertices snap to 1/256 pixel (OpenGL's: 8 subpixel bits) may
    give a pixel whose centre lies that near an occluding edge or a crease the other surface: on
    the OpenGL peer's renders that one pixel (off by 10-70% of the peak) was all that made 16 of
    1,600 correct fits of the calibration fail. `fitting._problem.tie_pixels` marks the pixels
    whose face changes, across a crease or to a face with which it shares no edge, when the sample
    moves by `TIE_SHIFT` (`shifted_cameras`); `edges="auto"` leaves them out of a point-sampled
    target. Here the cube's crease runs through the centres of column 20: exactly its 21 covered
    pixels are ties with Phong shading (the faces either side of each quad's diagonal share an
    edge: not ties), and flat shading adds the pixels that near a diagonal. A target whose
    column 20 shows the other face (our render with the camera moved by 1/256 pixel): the default
    fit recovers the truth (measured 2e-14) and explains it; `edges="keep"` fits those pixels and is
    flagged (systematic 8.4e-2 of the peak), rd 4% off and the highlight lost (rs 0; measured)."""
    from fitting._problem import TIE_SHIFT, shifted_cameras, tie_pixels

    scene = _crease_on_a_pixel_column()
    for camera in (scene.camera, dp.Camera.look_at((0.5, 1.0, 3.0), (0.0, 0.0, 0.0), fov_y=40, width=64, height=48)):
        points = np.array([[0.3, 0.2, 0.1], [-0.4, 0.1, -0.5], [0.0, -0.3, 0.6]])
        x, y, _ = (np.asarray(a, np.float64) for a in camera.to_pixels(points))
        moved = [np.asarray(c.to_pixels(points)[:2], np.float64) for c in shifted_cameras(camera)]
        for (mx, my), (dx, dy) in zip(moved, ((-1, 0), (1, 0), (0, -1), (0, 1))):  # left, right, up, down
            # By the shift (1 + t^2) along the move (t below 0.2 here), float32's rounding (1e-2 of it) across.
            np.testing.assert_allclose(np.abs(mx - x), abs(dx) * TIE_SHIFT, rtol=4e-2, atol=1e-2 * TIE_SHIFT)
            np.testing.assert_allclose(np.abs(my - y), abs(dy) * TIE_SHIFT, rtol=4e-2, atol=1e-2 * TIE_SHIFT)
    faces = np.asarray(scene.mesh.faces)
    base = np.asarray(dp.rasterize(scene).face_id)
    shifted = [np.asarray(dp.rasterize(dp.Scene(scene.mesh, c, scene.lights, scene.ambient)).face_id)
               for c in shifted_cameras(scene.camera)]
    column = np.zeros(base.shape, bool)
    column[10:31, 20] = True
    assert np.array_equal(base >= 0, np.pad(np.ones((21, 29), bool), ((10, 10), (6, 6)))), "the cube's footprint"
    assert np.array_equal(tie_pixels(base, shifted, faces, smooth=True), column)
    flat = tie_pixels(base, shifted, faces, smooth=False)
    assert np.all(flat[column]) and flat.sum() > column.sum()
    truth = dict(ra=0.2, rd=0.6, rs=0.3, h=20.0)
    ours = np.asarray(dp.render(scene, dp.Material(**truth)), np.float64)
    c = scene.camera
    nudged = [dp.Scene(scene.mesh, dp.Camera.orthographic(np.array(c.eye) + d, np.array(c.target) + d, ortho_height=2.0,
                                                          width=41, height=41), scene.lights, scene.ambient)
              for d in (np.array([2.0 / 41 / 256, 0.0, 0.0]), np.array([-2.0 / 41 / 256, 0.0, 0.0]))]
    other = [np.asarray(dp.render(s, dp.Material(**truth)), np.float64) for s in nudged]
    other = next(o for o in other if np.any(np.abs(o - ours)[column] > 0.1 * ours.max()))
    target = np.where(column[..., None], other, ours)  # another rasterizer's choice at the crease only
    auto = fitting.fit(target, scene, model="gray")
    kept = fitting.fit(target, scene, model="gray", edges="keep")
    assert auto.masked_edges == 21 and auto.success and auto.explained, auto.message
    assert max(relative_errors(auto.params, truth).values()) < 1e-10, auto.params
    assert kept.masked_edges == 0 and kept.explained is False and relative_errors(kept.params, truth)["rd"] > 2e-2


def test_a_truth_at_h_one_under_noise_is_found_at_the_bound():
    """h = 1 (the model's bound) at 1% noise, 100 seeded fits at 40x40: the softplus that keeps
    h >= 1 flattens the loss near it, and 9 of these 100 (counting edge pixels) stalled at h ~ 1.0007 or at 1
    with the loss still decreasing ("stopped away from a minimum"); the finish now minimises the
    exact least-squares profile in h over a bracket at 1 (`_exact_at_bounds`). Measured: 0 of 100."""
    scene, _, _ = case_problem(SPHERE)
    truth = dict(ra=0.25, rd=0.6, rs=0.45, h=1.0)
    target = np.asarray(dp.render(scene, dp.Material(**truth)))
    peak = float(target.max())
    failed, hs = [], []
    for seed in range(100):
        r = fitting.fit(_noisy(target, 0.01 * peak, seed), scene, model="gray")
        hs.append(r.params["h"])
        if not r.success:
            failed.append((seed, r.params["h"], r.message))
    assert len(failed) <= 1, failed
    assert 1.0 <= min(hs) and np.median(hs) < 1.01


def test_the_share_of_adjacent_boxes_follows_the_noise_correlation():
    """`fitting._verdict._adjacent` (what the second difference of adjacent 3x3 sums keeps of the
    variance independent boxes would give) against its formula with the known correlations, over
    30 draws on a 20x20 patch: a 3x3 binomial blur (rho 2/3 and 1/6 along each axis: 0.778), 2x2
    binning (rho 1/2 on average: 0.867) and white noise (1). Medians within 0.04 (measured
    0.78, 0.85-0.86 and 0.96-0.99)."""
    from benchmarks.verdict_calibration import _binned, _blur
    from fitting._verdict import Neighbourhoods, _adjacent

    counted = np.zeros((40, 40, 3), bool)
    counted[10:30, 10:30] = True
    near = Neighbourhoods.of(counted)

    def share(rho1, rho2):
        box0, box1 = 3 + 4 * rho1 + 2 * rho2, rho1 + 2 * rho2
        return (6 * box0 - 8 * box1) / (6 * box0)

    for noise, want in ((lambda g: _blur(g.standard_normal((40, 40, 3))), share(2 / 3, 1 / 6)),
                        (lambda g: _binned(g, (40, 40, 3)), share(0.5, 0.0)),
                        (lambda g: g.standard_normal((40, 40, 3)), 1.0)):
        draws = [np.where(counted, noise(np.random.default_rng(seed)), 0.0) for seed in range(30)]
        for axis in (0, 1):
            got = np.median([_adjacent([x], [near], axis) for x in draws])
            assert abs(got - want) < 0.04, (axis, got, want)


@pytest.mark.parametrize("distance", [1.0, 1.4])
def test_correlated_noise_on_a_small_object_is_explained(distance):
    """A cone in a 40-pixel image, with 1% noise blurred by a 3x3 binomial. At distance 1 (268
    pixels) its 3x3-mean noise estimate with taps 4 apart has 18 responses, too few (it fell back
    to white noise: structure 121), so taps 3 apart are used (`fitting._verdict.NARROW`), divided
    by the share adjacent boxes keep (`_adjacent`): structure 0.62 (0.81 undivided). At 1.4 (132
    pixels) those have none either, so three boxes in a line are used: structure 0.65 (0.70
    undivided; it read as white noise before, and was flagged). A moved light on the same target
    is still flagged (54 and 39)."""
    mesh = dp.load_mesh(DATA / "cone.obj").normalized()
    cam = dp.Camera.look_at((0.6 * distance, 1.0 * distance, 2.8 * distance), (0.0, 0.0, 0.0), fov_y=50,
                            width=40, height=40)
    scene = dp.Scene(mesh, cam, dp.PointLights([[2.0, 2.0, 3.0]], [1.0]), 0.15)
    truth = dp.Material(0.25, 0.6, 0.45, 25.0)
    t = np.asarray(dp.render(scene, truth))
    noise = 0.01 * t.max() * np.random.default_rng(1).standard_normal(t.shape)
    r = fitting.fit(t + _blur(noise), scene, model="gray")
    assert r.success and r.explained and r.structure < 1.5 and r.noise_correlation > 50, (r.structure, r.message)
    moved = dp.Scene(mesh, cam, dp.PointLights([[2.5, 2.0, 3.0]], [1.0]), 0.15)
    wrong = fitting.fit(np.asarray(dp.render(moved, truth)) + noise, scene, model="gray")
    assert wrong.explained is False and wrong.structure > 20
