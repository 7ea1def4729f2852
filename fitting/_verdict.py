"""Does the model explain the target? Residuals against the noise the target itself shows.

A misfit is called when the residuals are both *significant* (spatially structured beyond
what the target's own noise and storage explain) and *large* (a systematic part above a
stated `tolerance` of the target's peak): a model that explains an image to 1e-5 of its
peak is not wrong because another renderer's float32 arithmetic differs there.

**Pixel noise.** `sigma` is estimated from the pixels themselves (Immerkaer 1996): the
response of the 3x3 mask `N = [1 -2 1]^T [1 -2 1]` at every value whose 3x3 neighbourhood
counts. `N` cancels every image that is linear in the row or in the column direction, while
white noise of deviation sigma gives a response of deviation `6 sigma`, so
`sigma = 1.4826 median|N * e| / 6`. It is applied to the residual `e` (target less fit).

**Correlated noise.** Blurred, binned, demosaiced or resampled noise is correlated between
neighbouring pixels: `N` sees only its high frequencies (a 3x3 binomial blur leaves ~1/10 of
sigma there), while the 3x3 means that `structure` reads keep its low ones. So the variance
of a 3x3 mean of the noise is estimated directly, one scale up, by the same robust estimator:
`N` dilated by `SPACING` (= 4) applied to the image of 3x3 sums `B`, at the values whose nine
3x3 boxes all count. Boxes 4 pixels apart are disjoint with a one-pixel gap, so for noise
correlated over at most that (binning, demosaicing; a 3x3 blur's correlation at two pixels is
1/36) the nine sums are independent and the response has deviation `6 sd(B)`:
`var_box = (1.4826 median|N_4 * B| / 6)^2 / 81`, whatever the correlation inside a box. Where
that leaves fewer than `MIN_PIXELS` responses (an object of under ~20 pixels across: the taps
span 11), taps `NARROW` = 3 apart (adjacent boxes, a 9-pixel span) are used instead: exact for
noise correlated within a box; noise correlated across the boxes' border (a blur) leaves adjacent
boxes correlated, which the second difference cancels in part (a 3x3 binomial blur read 0.6 of its
variance), so it is divided by that share, from the noise's correlation at 1 and 2 pixels along
rows and columns (`_adjacent`): over 400 of the calibration's blurred scenes the false alarms went
from 11 to 4. Where even
those are too few (an object under ~10 pixels across, or thin), three adjacent boxes in a line,
along rows and along columns (a 9 x 3 span): their second difference `(1, -2, 1)` has deviation
`sqrt(6) sd(B)`, so `var_box = (1.4826 median|r|)^2 / 6 / 81`. Over 80 fits of the calibration's
scenes with blurred or binned 1% noise (sizes 40²-256²) it took the false alarms from 5 to 1, the
four it removed all of objects at 40² that had no estimate before. A smooth misfit leaks into it
more than into the nine-box estimate, so it lowers a small object's misfit's structure more too. For
white noise it equals `sigma^2 / 9`; `noise_correlation = 9 var_box / sigma^2` (1 for white
noise) is reported. A misfit leaks into it more than into `N` (its taps span 11 pixels: on a
40-pixel object a moved highlight raises it to 2-3 over white noise, which halves the
structure), so it is used only between `CORRELATED` = (4, 400): a 3x3 blur reads ~150, 2x2
binning ~25, noise through JPEG 10-20, while a noise-free target's misfit, which is all the box
estimate then sees, reads 2e3 to 1e6. Outside, the noise is taken as independent, `sigma^2 / 9`.

**Storage.** A target stored in a coarser format than its values (8- or 16-bit sRGB codes,
half floats, RGBE, float32 data in a float64 array: `fitting._encoding`) carries a rounding
error of variance `q^2 / 12` per value (`q` its step there). It is not independent between
neighbours (a smooth gradient quantised to 8 bits bands), so the floor it sets on the variance
of a 3x3 mean is the whole `q^2 / 12`, averaged over the box, not a ninth of it.

**Structure.** A model that does not explain the image leaves smooth residuals; noise leaves
residuals whose 3x3 means `b_j` have the variance `v_j` above. So

    structure = sum_j b_j^2 / sum_j v_j,   v_j = var_box 9 / n_j + mean_{3x3}(q^2 / 12)_j

over the counted values (`n_j` of whose 3x3 neighbours count) is about 1 when the residuals
are the noise, and grows with any misfit. `noise_ratio = rmse / sigma` is reported beside it.
`var_box` is floored at rounding level (`ROUNDING` ulps of the target's peak in the coarser of
the solve's and the target's own float precision, or the solver's `rtol` of it if larger, over
9), so an exact fit is not flagged for its rounding, nor for stopping within its tolerance.

**Size.** `systematic = sqrt(max(mean_j b_j^2 - mean_j v_j, 0))`, relative to the target's peak:
the root-mean-square of the smooth residual beyond what the noise explains ("the model explains
the target to 0.04% of its peak").

**Verdict.** The model does not explain the target when `structure > STRUCTURE_MAX` (= 2; its
spread under noise is a few `1 / sqrt(m)` for `m` values) *and* `systematic > tolerance`
(`DEFAULT_TOLERANCE` = 1e-3 of the peak, by default: a float32 render, ours or OpenGL's, differs
from the float64 model by ~1e-7 of its peak; an antialiased image (a camera, Mitsuba) differs
from the point-sampled model inside the silhouette too, by the shading's curvature over the
pixel, 2e-4 to 4e-4 of the peak on a 30-pixel sphere; the misfits of the calibration, noise-free,
leave 2.5e-3 (a Phong highlight fitted as Blinn) to 7e-2 (an RGB target fitted gray)). With a robust loss, residuals beyond `OUTLIER` pixel deviations are left out (the
loss already treats them as outliers) and counted.

**Limits.** Noise correlated over more than a pixel's gap (strong blurs, JPEG's 8x8 blocks)
still reads partly as structure. Fewer than `MIN_PIXELS` usable neighbourhoods: no verdict
(`structure` is NaN, nothing is flagged). Calibrated by `benchmarks/verdict_calibration.py`.
"""

from dataclasses import dataclass

import numpy as np

STRUCTURE_MAX = 2.0
DEFAULT_TOLERANCE = 1e-3
SPACING = 4
NARROW = 3  # the box estimate's taps where SPACING leaves fewer than MIN_PIXELS responses (small objects)
SMOOTH = 1.6  # `_adjacent`: V_3 / V_2 beyond this is a smooth residual, not noise (noise within 2 pixels: 1-1.3)
CORRELATED = (4.0, 400.0)  # the box estimate over the white-noise one read as correlated noise between these
ROUNDING = 64
OUTLIER = 5.0
MIN_PIXELS = 50


def _pad(a: np.ndarray, k: int = 1) -> np.ndarray:
    out = np.zeros((a.shape[0] + 2 * k, a.shape[1] + 2 * k) + a.shape[2:], a.dtype)
    out[k:-k, k:-k] = a
    return out


def _three(a: np.ndarray, k: int, axis: int, middle: float) -> np.ndarray:
    """The correlation of `a` (H, W, ...), zeros outside, with the taps `(1, middle, 1)` `k` pixels
    apart along `axis` (1: along rows, 0: along columns); `(H, W, ...)`."""
    p = _pad(a, k)
    h, w = a.shape[:2]
    p0, p1, p2 = ((p[k : k + h, :w], p[k : k + h, k : k + w], p[k : k + h, 2 * k :]) if axis == 1 else
                  (p[:h, k : k + w], p[k : k + h, k : k + w], p[2 * k :, k : k + w]))
    return p0 + (p1 if middle == 1 else middle * p1) + p2


def _second_difference(a: np.ndarray, k: int = 1) -> np.ndarray:
    """The correlation of `a` (H, W, C), zeros outside, with N = outer((1, -2, 1), (1, -2, 1))
    dilated by `k` (taps `k` pixels apart): rows, then columns."""
    return _three(_three(a, k, 1, -2), k, 0, -2)


def _box(a: np.ndarray):
    """3x3 sums of `a` (H, W, C) with zeros outside: `(H, W, C)`."""
    return _three(_three(a, 1, 1, 1), 1, 0, 1)


def _median(a: np.ndarray) -> float:
    """`np.median` of a 1-d array, from one single-pivot partition (numpy's two-pivot one for an
    even size is several times slower)."""
    k = a.size // 2
    part = np.partition(a, k)
    return float(part[k]) if a.size % 2 else float((part[:k].max() + part[k]) / 2)


@dataclass(frozen=True)
class Neighbourhoods:
    """What the statistics read of which values count, in one image `(H, W, 3)`: fixed per pixel
    layout, so a fit's diagnostics keep it for the next fit of the same pixels.

    **Attributes:** `counted` (bool); `counts` (their 3x3 sums, `_box`); `full` (flat indices of
    the values whose whole 3x3 neighbourhood counts); `inverse` (`1 / counts` where counted, else 0);
    `num_counted`; `spaced` (flat indices of the values at which the nine 3x3 boxes `SPACING`
    apart, of the dilated mask, all count in full); `narrow` (the same `NARROW` apart).
    """

    counted: np.ndarray
    counts: np.ndarray
    full: np.ndarray
    inverse: np.ndarray
    num_counted: int
    spaced: np.ndarray
    narrow: np.ndarray
    rows: np.ndarray
    columns: np.ndarray

    @classmethod
    def of(cls, counted: np.ndarray) -> "Neighbourhoods":
        counts = _box(counted.astype(np.float32))  # counts up to 9: exact
        inverse = np.where(counted, 1.0 / np.maximum(counts, 1).astype(np.float64), 0.0)
        whole = (counts == 9).astype(np.float32)
        return cls(counted, counts, np.flatnonzero(counts == 9), inverse, int(counted.sum()), _taps(whole, SPACING),
                   _taps(whole, NARROW), *_line_taps(whole, NARROW))

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.counted, self.counts, self.full, self.inverse, self.spaced, self.narrow,
                                      self.rows, self.columns))


def _taps(whole: np.ndarray, k: int) -> np.ndarray:
    """Flat indices where the mask dilated by `k` reads nine full boxes: where the 3x3 sum, taps
    `k` apart, of the full-box indicators `whole` is 9."""
    return np.flatnonzero(_three(_three(whole, k, 1, 1), k, 0, 1) == 9)


def _line_taps(whole: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices where three full boxes `k` apart lie along the row, and along the column."""
    return tuple(np.flatnonzero(_three(whole, k, axis, 1) == 3) for axis in (1, 0))


def noise_sigma(values: list[np.ndarray], near: list[Neighbourhoods]) -> tuple[float, int]:
    """Robust noise deviation of images, and how many mask responses it used.

    **Arguments:** `values`: `(H, W, 3)` images, zero where a value does not count; `near`:
    their `Neighbourhoods`. **Returns:** `(sigma, n)`; sigma is NaN when `n == 0`.
    """
    r = [np.take(_second_difference(x), nb.full) for x, nb in zip(values, near)]  # the mask N
    r = np.abs(np.concatenate(r)) if r else np.zeros(0)
    if r.size == 0:
        return float("nan"), 0
    return 1.4826 * _median(r) / 6.0, int(r.size)


def box_variance(values: list[np.ndarray], near: list[Neighbourhoods]) -> tuple[float, int]:
    """Robust variance of the noise's 3x3 mean, correlation within a box included, and how many
    responses it used: `(1.4826 median|N_SPACING * B| / 6)^2 / 81` over `Neighbourhoods.spaced`,
    `B` the 3x3 sums (NaN when there are none)."""
    for k, at in ((SPACING, "spaced"), (NARROW, "narrow")):
        r = [np.take(_second_difference(_box(x), k), getattr(nb, at)) for x, nb in zip(values, near)]
        r = np.abs(np.concatenate(r)) if r else np.zeros(0)
        if r.size >= MIN_PIXELS:
            shared = 1.0 if k == SPACING else _adjacent(values, near, 1) * _adjacent(values, near, 0)
            return (1.4826 * _median(r) / 6.0) ** 2 / 81.0 / shared, int(r.size)
    # Too small an object for nine boxes: three adjacent ones in a line, along rows and columns
    # (a 9 x 3 span). Their second difference has deviation sqrt(6) sd(B).
    r = [np.take(_three(b, NARROW, axis, -2), getattr(nb, at)) for x, nb in zip(values, near)
         for b in [_box(x)] for axis, at in ((1, "rows"), (0, "columns"))]
    r = np.abs(np.concatenate(r)) if r else np.zeros(0)
    if r.size == 0:
        return float("nan"), 0
    shared = np.sqrt(_adjacent(values, near, 1) * _adjacent(values, near, 0))
    return (1.4826 * _median(r)) ** 2 / 6.0 / 81.0 / shared, int(r.size)


def _adjacent(values: list[np.ndarray], near: list[Neighbourhoods], axis: int) -> float:
    """What the second difference of adjacent 3x3 sums (`NARROW` apart) keeps along `axis` of the
    variance it would have for independent boxes, `(6 c0 - 8 c1) / (6 c0)`: adjacent boxes share the
    noise's correlation across their border (`c1 = rho1 + 2 rho2`, `c0 = 3 + 4 rho1 + 2 rho2` in a
    pixel's variance). The noise's correlations at 1 and 2 pixels along the axis come from the robust
    variances `V_k` of the residual's second differences `k` apart (1, 2, 3), which cancel a linear
    trend as `N` does: `V_k = 6 C0 - 8 C(k) + 2 C(2k)` with `C(3) = C(4) = 0`. 1 where there are too
    few responses, or where `V_3 > SMOOTH V_2`: a smooth residual's grow as `k^4` (a misfit, which the
    division would hide: it cost 11 of 400 moved-light detections at 1% before this test, 2 with it).
    A 3x3 binomial blur keeps 0.78 (its `rho` 2/3 and 1/6), so the estimate from adjacent boxes read
    it 0.6 of its size."""
    v = []
    for k in (1, 2, 3):
        r = [np.take(_three(x, k, axis, -2), np.flatnonzero(_three(nb.counted.astype(np.float32), k, axis, 1) == 3))
             for x, nb in zip(values, near)]
        r = np.abs(np.concatenate(r)) if r else np.zeros(0)
        if r.size < MIN_PIXELS:
            return 1.0
        v.append((1.4826 * _median(r)) ** 2)
    c0 = v[2] / 6
    if not c0 > 0 or v[2] > SMOOTH * v[1]:  # a smooth residual's (a misfit's) grow as k^4: 81 / 16
        return 1.0
    c2 = (v[2] - v[1]) / 8
    c1 = (v[2] + 2 * c2 - v[0]) / 8
    rho1, rho2 = (float(np.clip(c / c0, 0.0, 0.99)) for c in (c1, c2))
    box0, box1 = 3 + 4 * rho1 + 2 * rho2, rho1 + 2 * rho2
    return (6 * box0 - 8 * box1) / (6 * box0)


def structure(values: list[np.ndarray], near: list[Neighbourhoods], var_box: float, floors: list,
              outlier: float | None) -> tuple[float, float, int]:
    """`sum b_j^2 / sum v_j` over counted values (the module's docstring), the mean squared 3x3
    mean beyond the noise's share (`systematic^2`), and the outliers left out.

    **Arguments:** `values`: the residuals `(H, W, 3)`, zero where a value does not count;
    `near`: their `Neighbourhoods`; `var_box`: the noise's variance of a full 3x3 mean;
    `floors`: per image `None` or the storage's rounding variance `q^2 / 12` per value `(H, W, 3)`;
    `outlier`: leave out residuals beyond this (None: keep all).
    """
    num, den, count, dropped = 0.0, 0.0, 0, 0
    for x, nb, floor in zip(values, near, floors):
        if outlier is not None:
            far = np.abs(x) > outlier  # zero where not counted: never far
            dropped += int(far.sum())
            if far.any():
                x, nb = np.where(far, 0.0, x), Neighbourhoods.of(nb.counted & ~far)
                floor = None if floor is None else np.where(far, 0.0, floor)
        s = _box(x)
        num += float(np.vdot(s * s * nb.inverse, nb.inverse))  # sum of squared 3x3 means
        den += 9.0 * var_box * float(nb.inverse.sum())
        if floor is not None:
            den += float(np.vdot(_box(floor), nb.inverse))
        count += nb.num_counted
    if not count or not den > 0:
        return float("nan"), float("nan"), dropped
    return num / den, max(num - den, 0.0) / count, dropped


def verdict(values: list[np.ndarray], near: list[Neighbourhoods], floors: list | None = None, *, peak: float,
            eps: float, robust: bool, tolerance: float = DEFAULT_TOLERANCE) -> dict:
    """The goodness-of-fit statistics and whether the model explains the target.

    **Arguments:** `values`: the residual images `(H, W, 3)` in units of the target's `peak`
    (targets of 1e150 must not overflow the squares), zero where a value does not count,
    cropped to the counted values' bounding box (the filters see zeros outside either way);
    `near`: their `Neighbourhoods`; `floors`: per image `None` or the storage's rounding
    variance `q^2 / 12` per value, in units of the peak squared, laid out as `values`;
    `eps`: the rounding level the noise is floored at; `tolerance`: the systematic residual,
    relative to the peak, below which no misfit is called.

    **Returns:** a dict: `noise_sigma` (from the target, floored at rounding), `noise_ratio`
    (rmse / noise_sigma), `noise_correlation` (the noise's 3x3-mean variance over that of
    independent noise), `structure`, `systematic` (relative to the peak), `outliers` (left out,
    robust losses only), `explained` (True, False, or None when there are too few pixels to judge).
    """
    sigma, n = noise_sigma(values, near)
    var_box, n_box = box_variance(values, near)
    if n < MIN_PIXELS or not np.isfinite(sigma):
        return dict(noise_sigma=float("nan"), noise_ratio=float("nan"), noise_correlation=float("nan"),
                    structure=float("nan"), systematic=float("nan"), tolerance=tolerance, outliers=0, explained=None)
    floor = ROUNDING * eps
    sigma = max(sigma, floor)
    correlation = 9 * var_box / sigma**2 if n_box >= MIN_PIXELS and np.isfinite(var_box) else float("nan")
    if not CORRELATED[0] < correlation < CORRELATED[1]:
        var_box = sigma**2 / 9  # independent noise (or too small an image to tell)
    var_box = max(var_box, floor**2 / 9)
    squares = sum(float(np.vdot(x, x)) for x in values)
    m = sum(nb.num_counted for nb in near)
    rmse = float(np.sqrt(squares / m)) if m else float("nan")
    floors = floors or [None] * len(values)
    # Outliers: beyond OUTLIER deviations of a value, the larger of the fine and the box estimate's.
    outlier = OUTLIER * max(sigma, 3 * np.sqrt(var_box)) if robust else None
    stat, excess, dropped = structure(values, near, var_box, floors, outlier)
    systematic = float(np.sqrt(excess)) if np.isfinite(excess) else float("nan")
    misfit = bool(stat > STRUCTURE_MAX and systematic > tolerance)
    return dict(noise_sigma=sigma * peak, noise_ratio=rmse / sigma, noise_correlation=correlation,
                structure=stat, systematic=systematic, tolerance=tolerance, outliers=dropped, explained=not misfit)


def misfit_message(stats: dict, model: str, options: dict) -> str:
    """What to say, and what to try, when the model does not explain the target."""
    tries = []
    if model != "rgb":
        tries.append("model='auto' (coloured highlights or materials need model='rgb')")
    if options.get("shading") != "auto":
        tries.append("shading='auto' (a Gouraud-shaded target needs shading='gouraud')")
    if options.get("specular") != "auto":
        tries.append("specular='auto' (Phong vs Blinn highlights)")
    if options.get("shadows") is False:
        tries.append("shadows=True where the mesh blocks a light from parts of itself (cast shadows)")
    tries.append("check the scene: camera, lights, mesh and ambient must be those of the target")
    return (f"the model does not explain the target: its residuals are spatially structured"
            f" (structure {stats['structure']:.3g} > {STRUCTURE_MAX:g}) and their systematic part is"
            f" {stats['systematic']:.2g} of the target's peak (tolerance {stats['tolerance']:.2g}; rmse"
            f" {stats['noise_ratio']:.3g} x the noise {stats['noise_sigma']:.3g} estimated from the target); try "
            + "; ".join(tries))
