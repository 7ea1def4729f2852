"""Does the model explain the target? Residuals against the noise the target itself shows.

**Noise.** `sigma` is estimated from the pixels themselves (Immerkaer 1996), not from the
fit's RSS: the response of the 3x3 mask `N = [1 -2 1]^T [1 -2 1]` at every pixel whose 3x3
neighbourhood counts. `N` cancels every image that is at most linear in the row or in the
column direction (smooth shading, smooth model error), while white noise of deviation sigma
gives a response of deviation `6 sigma`; the median absolute response, robust to the few
pixels at highlights and edges, gives `sigma = 1.4826 median|N * x| / 6`. It is applied to
the target less the fitted image: a sphere's own curvature at its rim reads through `N` as
noise of ~3e-4 of the peak at 40x40 pixels, the residual's does not, and `N` removes the smooth
error a wrong model leaves, so sigma is the target's noise either way. Signal left in the
response can only raise sigma, which makes the verdict more lenient, never harsher.

**Structure.** A model that does not explain the image leaves smooth residuals; noise leaves
independent ones. Averaging the residuals over each pixel's counted 3x3 neighbourhood keeps
the first and divides the variance of the second by the number averaged, `n_j`, so

    structure = mean_j( n_j mean_{3x3}(e)_j^2 ) / sigma^2

is about 1 when the residuals are the noise, and `1 + 9 b^2 / sigma^2` for a smooth bias `b`.
`noise_ratio = rmse / sigma` (about 1 when the residuals are the noise) is reported beside it.

**Verdict.** The model does not explain the target when `structure > STRUCTURE_MAX` (= 2: on
the catalog at 0.1-5% noise it never exceeded 1.06, its spread under noise being about
`3 / sqrt(m)` for `m` values; a smooth error of a third of the noise over the whole image
reaches it, a local one (a highlight's wrong shape) must be larger). `sigma` is floored at
rounding level (`ROUNDING` ulps of the target's peak in the coarser of the solve's and the target's own
float precision, or the solver's `rtol` of it if
larger), so an exact fit is not flagged for its rounding, nor for stopping within the
solver's tolerance. With a robust loss, residuals beyond `OUTLIER` sigma are left out (the
loss already treats them as outliers) and counted. Calibrated by `benchmarks/verdict_calibration.py`.

**Limits.** The noise must be roughly independent between neighbouring pixels: demosaiced,
compressed or blurred photographs have correlated noise, which reads as structure. Fewer than
`MIN_PIXELS` usable neighbourhoods: no verdict (`structure` is NaN, nothing is flagged).
"""

from dataclasses import dataclass

import numpy as np

STRUCTURE_MAX = 2.0
ROUNDING = 64
OUTLIER = 5.0
MIN_PIXELS = 50


def _pad(a: np.ndarray) -> np.ndarray:
    out = np.zeros((a.shape[0] + 2, a.shape[1] + 2) + a.shape[2:], a.dtype)
    out[1:-1, 1:-1] = a
    return out


def _second_difference(a: np.ndarray) -> np.ndarray:
    """The 3x3 correlation of `a` (H, W, C), zeros outside, with N = outer((1, -2, 1), (1, -2, 1)): rows, then columns."""
    p = _pad(a)
    rows = p[:, :-2] - 2 * p[:, 1:-1] + p[:, 2:]
    return rows[:-2] - 2 * rows[1:-1] + rows[2:]


def _box(a: np.ndarray):
    """3x3 sums of `a` (H, W, C) with zeros outside: `(H, W, C)`."""
    p = _pad(a)
    rows = p[:, :-2] + p[:, 1:-1] + p[:, 2:]
    return rows[:-2] + rows[1:-1] + rows[2:]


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
    `num_counted`.
    """

    counted: np.ndarray
    counts: np.ndarray
    full: np.ndarray
    inverse: np.ndarray
    num_counted: int

    @classmethod
    def of(cls, counted: np.ndarray) -> "Neighbourhoods":
        counts = _box(counted.astype(np.float32))  # counts up to 9: exact
        inverse = np.where(counted, 1.0 / np.maximum(counts, 1).astype(np.float64), 0.0)
        return cls(counted, counts, np.flatnonzero(counts == 9), inverse, int(counted.sum()))

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.counted, self.counts, self.full, self.inverse))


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


def structure(values: list[np.ndarray], near: list[Neighbourhoods], sigma: float, outlier: float | None
              ) -> tuple[float, int]:
    """`mean(n_j box_mean(e)_j^2) / sigma^2` over counted values, and the outliers left out.

    **Arguments:** `values`: the residuals `(H, W, 3)`, zero where a value does not count;
    `near`: their `Neighbourhoods`; `outlier`: leave out residuals beyond `outlier * sigma`
    (None: keep all).
    """
    num, count, dropped = 0.0, 0, 0
    for x, nb in zip(values, near):
        if outlier is not None:
            far = np.abs(x) > outlier * sigma  # zero where not counted: never far
            dropped += int(far.sum())
            x, nb = np.where(far, 0.0, x), Neighbourhoods.of(nb.counted & ~far)
        s = _box(x)
        num += float(np.vdot(s * s, nb.inverse))
        count += nb.num_counted
    return (num / count / sigma**2 if count else float("nan")), dropped


def verdict(values: list[np.ndarray], near: list[Neighbourhoods], *, peak: float, eps: float, robust: bool) -> dict:
    """The goodness-of-fit statistics and whether the model explains the target.

    **Arguments:** `values`: the residual images `(H, W, 3)` in units of the target's `peak`
    (targets of 1e150 must not overflow the squares), zero where a value does not count,
    cropped to the counted values' bounding box (the filters see zeros outside either way);
    `near`: their `Neighbourhoods`; `eps`: the rounding level the noise is floored at.

    **Returns:** a dict: `noise_sigma` (from the target, floored at rounding), `noise_ratio`
    (rmse / noise_sigma), `structure`, `outliers` (left out, robust losses only),
    `explained` (True, False, or None when there are too few pixels to judge).
    """
    sigma, n = noise_sigma(values, near)
    floor = ROUNDING * eps
    if n < MIN_PIXELS or not np.isfinite(sigma):
        return dict(noise_sigma=float("nan"), noise_ratio=float("nan"), structure=float("nan"), outliers=0,
                    explained=None)
    sigma = max(sigma, floor)
    squares = sum(float(np.vdot(x, x)) for x in values)
    m = sum(nb.num_counted for nb in near)
    rmse = float(np.sqrt(squares / m)) if m else float("nan")
    stat, dropped = structure(values, near, sigma, OUTLIER if robust else None)
    return dict(noise_sigma=sigma * peak, noise_ratio=rmse / sigma, structure=stat, outliers=dropped,
                explained=bool(stat <= STRUCTURE_MAX))


def misfit_message(stats: dict, model: str, options: dict) -> str:
    """What to say, and what to try, when the model does not explain the target."""
    tries = []
    if model != "rgb":
        tries.append("model='auto' (coloured highlights or materials need model='rgb')")
    if options.get("shading") != "auto":
        tries.append("shading='auto' (a Gouraud-shaded target needs shading='gouraud')")
    if options.get("specular") != "auto":
        tries.append("specular='auto' (Phong vs Blinn highlights)")
    tries.append("check the scene: camera, lights, mesh and ambient must be those of the target")
    return (f"the model does not explain the target: its residuals are spatially structured"
            f" (structure {stats['structure']:.3g} > {STRUCTURE_MAX:g}; rmse {stats['noise_ratio']:.3g} x the noise"
            f" {stats['noise_sigma']:.3g} estimated from the target); try " + "; ".join(tries))
