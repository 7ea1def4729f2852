"""`FitResult` and the honest part of a fit: standard errors, correlations and identifiability.

Uncertainty comes from the Jacobian `J` of the weighted residuals with respect to the
physical parameters at the solution: `cov = s^2 (J^T J)^-1`, `s^2 = RSS / (m - k)`. A
parameter is reported not identifiable, with `stderr = inf`, when the image carries no
information on it: no highlight in view (rs, h), rs ~ 0 (h), a (near) zero Jacobian
column, or a column (near) collinear with others (a variance inflation factor beyond
1e8: e.g. ambient and diffuse under a constant N.L). Its covariance is then computed
without it rather than through a pseudo-inverse.
"""

import json
from dataclasses import dataclass, field, fields, replace

import numpy as np

import diffphong as dp

from ._linear import diffuse_rss
from ._model import Model
from ._problem import _LRU, _REUSE_BYTES, put_rows
from ._verdict import DEFAULT_TOLERANCE, Neighbourhoods, misfit_message, verdict

NO_HIGHLIGHT = 1e-4  # peak specular / peak diffuse below this: no highlight in view
MAX_VIF = 1e8
Z95 = 1.959963984540054  # two-sided 95% normal quantile
H_DIVERGED = 1e4  # beyond the documented range 1..1000: a solve that ran off, not an answer
# A coefficient whose term, lit head-on by the scene's brightest light (ra: by the ambient light),
# would be this many times the target's peak: a flat valley's, not an answer (`in_range`).
COEFFICIENT_RANGE = 100.0


@dataclass(frozen=True)
class FitResult:
    """The outcome of `fitting.fit`, in physical units.

    **Attributes:** `material` (`diffphong.Material`), `params`/`stderr` (dicts by
    parameter name; `stderr` is `inf` where not identifiable), `success`, `message`,
    `num_steps`, `loss` (`0.5 sum rho(r)`), `rmse` (weighted, over the `num_residuals`
    residuals that count), `correlation` (`k x k`, NaN for unidentifiable parameters),
    `condition_number` (of the column-normalised Jacobian), `identifiable` (name -> bool),
    `reasons` (name -> why not), `masked_saturated`, `masked_nonfinite`, `masked_edges` (pixel counts),
    `model`, `solver`, `options`; times: `wall_seconds` (the whole `fitting.fit` call, entry to
    return: every candidate of model selection, rasterisation and terms, compiles, solves and
    verdicts; NaN for a result not returned by `fit`), `compile_wall_seconds` (the part of it in
    which JAX traced, lowered or compiled any program, in any thread: `diffphong.compile_wall_seconds`),
    and the parts `compile_seconds` (compiling the solve), `run_seconds` (running it),
    `setup_seconds` (rasterisation, terms and their compiles), each summed over every candidate
    under model selection.
    Goodness of fit (`fitting._verdict`): `explained` (False: the model does not explain the
    target, and `success` is False; None: too few pixels to judge), `noise_sigma` (the noise
    estimated from the target), `noise_ratio` (rmse / noise_sigma), `noise_correlation` (the
    variance of the noise's 3x3 mean over that of independent noise: 1 for white noise),
    `structure` (about 1 when the residuals are the noise), `systematic` (the smooth residual
    beyond the noise, relative to the target's peak), `tolerance` (the systematic residual below
    which no misfit is called), `outliers`.
    `images()` and `residual_images()` give the fitted and residual images per target.
    A fit of an albedo map (`fit(albedo=...)`, `fitting._albedo`): `albedo` (the fitted `diffphong.Albedo`, NaN
    where a value is not determined), `albedo_stderr` `(K, 3)` and `albedo_determined` `(K,)`.

    **Range:** a success has finite parameters inside the model's range (`in_range`): h in
    [1, 1e4] (the documented 1..1000 and a decade of margin), and every coefficient at most
    `COEFFICIENT_RANGE` = 100 times the target's peak over its term's largest light (ra over the
    ambient `Ia`, rd and rs over the brightest light's `Ii`, per channel, over all views): a material
    that, lit head-on, would be 100 times brighter than anything in the target is a flat valley's
    answer (h run off with rs growing to match), not a measurement. The check covers every
    parameter, identifiable or not. An h reported not identifiable because rs ~ 0 is where the
    solve left it, inside that range: any h there fits the image as well (its `stderr` is `inf`),
    and `rs`, small or with an interval reaching 0, is the value at that h.
    """

    material: dp.Material | None
    params: dict
    stderr: dict
    success: bool
    message: str
    num_steps: int
    loss: float
    rmse: float
    num_residuals: int
    correlation: np.ndarray
    condition_number: float
    identifiable: dict
    reasons: dict
    masked_saturated: int
    masked_nonfinite: int
    model: str
    solver: str
    options: dict
    compile_seconds: float
    run_seconds: float
    setup_seconds: float
    wall_seconds: float = float("nan")
    compile_wall_seconds: float = float("nan")
    starts: int = 1
    starts_agreed: int = 1
    candidates: tuple = ()  # model selection: one dict per candidate (see fitting._select)
    warnings: tuple = ()
    explained: bool | None = None
    noise_sigma: float = float("nan")
    noise_ratio: float = float("nan")
    noise_correlation: float = float("nan")
    structure: float = float("nan")
    systematic: float = float("nan")
    tolerance: float = DEFAULT_TOLERANCE
    outliers: int = 0
    masked_edges: int = 0
    scene: dp.Scene | None = None  # a fit with free lights (`fit(free=...)`): the scene with the fitted lights
    # A fit of an albedo map (`fit(albedo=...)`, `fitting._albedo`): the fitted map (NaN where not determined),
    # its standard errors `(K, 3)` and which values the data determine `(K,)`.
    albedo: dp.Albedo | None = None
    albedo_stderr: np.ndarray | None = None
    albedo_determined: np.ndarray | None = None
    # For images(): the targets, their counted pixels and the fitted values there. Not the
    # problem's terms: a result that comes back from a worker carries no more than this.
    _views: tuple = field(default=(), repr=False, compare=False)
    _fitted: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.params)

    def images(self) -> list[np.ndarray]:
        """The fitted model image `(H, W, 3)` of each target (0 outside the fitted pixels)."""
        if self._fitted is None:
            raise ValueError("this result has no fitted image (the fit did not run)")
        out, start = [], 0
        for v in self._views:
            img = np.zeros(v.target.shape, self._fitted.dtype).reshape(-1, 3)
            put_rows(img, v.pixels, self._fitted[start : start + v.pixels.size])
            start += v.pixels.size
            out.append(img.reshape(v.target.shape))
        return out

    def albedo_images(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A texture fit's map as three `(Ht, Wt, 3)` images for `diffphong.write_image`: the fitted texels,
        their standard errors, and the mask (1 where the data determine the texel, else 0); a texel not
        determined is 0 in the first two (an 8-bit file holds no NaN; `albedo` and `albedo_stderr` keep
        NaN there). Write them as float files (`.exr`, `.tif`): 8 bits round the standard errors away."""
        if self.albedo is None or self.albedo.kind != "texture":
            raise ValueError("this result holds no fitted texture" + ("" if self.albedo is None else
                             f" (its map is of {self.albedo.kind}: `albedo.values`, `albedo_stderr`)"))
        determined = np.asarray(self.albedo_determined)[:, None]
        shape = self.albedo.shape + (3,)
        return (np.where(determined, np.asarray(self.albedo.values), 0.0).reshape(shape),
                np.where(determined, np.asarray(self.albedo_stderr), 0.0).reshape(shape),
                np.repeat(determined.astype(np.float64), 3, 1).reshape(shape))

    def _albedo_counts(self) -> tuple[int, float | None]:
        """An albedo fit's number of determined values and their standard errors' median (`None` if none)."""
        determined = np.asarray(self.albedo_determined)
        se = np.asarray(self.albedo_stderr)[determined]
        return int(determined.sum()), (float(np.median(se)) if se.size else None)

    def residual_images(self) -> list[np.ndarray]:
        """`fitted - target` per target, NaN where a pixel did not count."""
        return _residual_images(self._fitted, self._views)

    def to_dict(self) -> dict:
        """Plain JSON-able values (infinities and NaN as None): every public field, and `names`."""

        def clean(x):
            if isinstance(x, dp.Material):
                return clean(x.to_dict())
            if isinstance(x, dp.Scene):  # the fitted lighting: the mesh and camera are the caller's own
                lights = x.lights
                return clean({"lights": {"position": np.asarray(lights.position), "intensity": np.asarray(lights.intensity),
                                         "attenuation": np.asarray(lights.attenuation)}, "ambient": np.asarray(x.ambient)})
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, (list, tuple, np.ndarray)):
                return [clean(v) for v in np.asarray(x, dtype=object).tolist()] if np.ndim(x) else clean(np.asarray(x).item())
            if isinstance(x, (float, np.floating)):
                return float(x) if np.isfinite(x) else None
            if isinstance(x, (np.integer, np.bool_)):
                return x.item()
            return x

        out = {f.name: getattr(self, f.name) for f in fields(self) if not f.name.startswith("_")}
        if self.albedo is not None:  # summarised: the arrays stay on the result
            out["albedo"] = {"kind": self.albedo.kind, "values": self.albedo.size}
            # How many values are determined, and their standard errors' median.
            out["albedo_determined"], out["albedo_stderr"] = self._albedo_counts()
        return clean({**out, "names": list(self.names)})

    def to_json(self, indent: int = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    def timing(self) -> str:
        """The call's wall time and the parts of it spent compiling and running the solve, in words."""
        parts = f"{self.compile_seconds:.2f} s compiling the solve{'s' if self.candidates else ''}" \
                f" and {self.run_seconds * 1e3:.1f} ms solving"
        if not np.isfinite(self.wall_seconds):
            return parts
        every = f" ({self.compile_wall_seconds:.2f} s compiling in all)" if np.isfinite(self.compile_wall_seconds) else ""
        return f"{self.wall_seconds:.2f} s in all, of which {parts}{every}"

    def summary(self) -> str:
        """A human-readable table of the parameters with standard errors."""
        lines = [f"model {self.model}, solver {self.solver}: {'success' if self.success else 'FAILED'}"
                 f" ({self.message or 'converged'}), {self.num_steps} steps, rmse {self.rmse:.3g}, {self.timing()}"]
        for n in self.names:
            err = self.stderr[n]
            e = f"+/- {err:.3g}" if np.isfinite(err) else "not identifiable: " + self.reasons.get(n, "")
            lines.append(f"  {n:>6} = {self.params[n]:.6g}  {e}")
        if np.isfinite(self.structure):
            lines.append(f"  residuals: structure {self.structure:.3g} (about 1 for noise), rmse"
                         f" {self.noise_ratio:.3g} x the noise {self.noise_sigma:.3g} estimated from the target;"
                         + (f" the model explains the target to {100 * self.systematic:.2g}% of its peak"
                            if self.systematic > 0 else " no smooth residual beyond the noise")
                         + f" (tolerance {100 * self.tolerance:.2g}% of the peak)")
        if self.albedo is not None:
            count, median = self._albedo_counts()
            lines.append(f"  albedo ({self.albedo.kind}): {count} of {self.albedo.size} values determined"
                         + (f", median standard error {median:.3g}" if median is not None else ""))
        if self.starts > 1:
            lines.append(f"  {self.starts_agreed} of {self.starts} starts reached this solution")
        if "free_selected" in self.options:
            lines.append(f"  free scene parameters: {self.options['free_selected']}")
        if "identified" in self.options:
            lines.append(f"  identified: {', '.join(self.options['identified'])}")
        if self.candidates:
            lines.append(f"  {'candidate':>36} {'k':>3} {'RSS':>11} {'BIC':>12}")
            for c in self.candidates:
                mark = " <- chosen" if c["chosen"] else ("" if c["success"] else f" (lost: {c.get('why') or 'not a success'})")
                lines.append(f"  {c['label']:>36} {c['k']:3d} {c['rss']:11.4e} {c['bic']:12.2f}{mark}")
        for w in self.warnings:
            if w != self.message:
                lines.append(f"  warning: {w}")
        if self.masked_saturated or self.masked_nonfinite or self.masked_edges:
            lines.append(f"  masked: {self.masked_saturated} saturated, {self.masked_nonfinite} non-finite,"
                         f" {self.masked_edges} edge pixel(s)")
        return "\n".join(lines)


def _view_residuals(fitted, views):
    """Per view, `fitted - target` at its pixels `(P_v, 3)` (all values, counted or not)."""
    start = 0
    for v in views:
        n = v.pixels.size
        yield fitted[start : start + n] - np.take(v.target.reshape(-1, 3), v.pixels, axis=0)  # take: 5x a fancy index
        start += n


def _residual_images(fitted, views) -> list[np.ndarray]:
    """`fitted - target` `(H, W, 3)` per view from the fitted rows, NaN where a value does not count."""
    out = []
    for v, r in zip(views, _view_residuals(fitted, views)):
        res = np.full(v.target.shape, np.nan).reshape(-1, 3)
        put_rows(res, v.pixels, r if np.all(v.weight > 0) else np.where(v.weight > 0, r, np.nan))
        out.append(res.reshape(v.target.shape))
    return out


# The last pixel layout's crop boxes, counted masks and their 3x3 counts (`_layout`), for the
# next fit of the same pixels (a study fits many targets of one scene).
_LAYOUT = _LRU(1)


def _layout(views) -> list[tuple]:
    """Per view, `(local, near)`: its rows' flat indices into the bounding box of its pixels,
    and the `fitting._verdict.Neighbourhoods` of the values that count there `(h, w, 3)`."""
    hit = _LAYOUT.lookup("last")
    if hit is not None and len(hit[0]) == len(views) and all(
            a[0] == v.target.shape and np.array_equal(a[1], v.pixels) and np.array_equal(a[2], v.weight > 0)
            for a, v in zip(hit[0], views)):
        return hit[1]
    out = []
    for v in views:
        width = v.target.shape[1]
        rows, cols = np.divmod(v.pixels, width)
        top, left = rows.min(), cols.min()
        shape = (rows.max() - top + 1, cols.max() - left + 1, 3)
        local = (rows - top) * shape[1] + (cols - left)
        counted = np.zeros(shape, bool)
        put_rows(counted.reshape(-1, 3), local, v.weight > 0)
        out.append((local, Neighbourhoods.of(counted)))
    if sum(near.nbytes for _, near in out) <= _REUSE_BYTES:
        _LAYOUT["last"] = ([(v.target.shape, v.pixels, v.weight > 0) for v in views], out)
    return out


def _goodness(fitted, problem, *, eps: float, robust: bool, tolerance: float = DEFAULT_TOLERANCE) -> dict:
    """`fitting._verdict.verdict` of the residual images, built cropped (`_layout`) in units of the peak,
    with each target's storage rounding (`fitting._encoding`) as its noise floor."""
    values, floors, layout = [], [], _layout(problem.views)
    for v, (local, near), r in zip(problem.views, layout, _view_residuals(fitted, problem.views)):
        x = np.zeros(near.counted.shape)
        r /= problem.peak
        every = near.num_counted == r.size
        put_rows(x.reshape(-1, 3), local, r if every else np.where(v.weight > 0, r, 0))
        values.append(x)
        step = v.encoding.step(np.take(v.target.reshape(-1, 3), v.pixels, axis=0))
        if step is None:
            floors.append(None)
            continue
        f = np.zeros(near.counted.shape)
        q = (step / problem.peak) ** 2 / 12
        if v.encoding.jpeg is not None:  # the compression's error at the model's image, the target elsewhere
            image = v.target.astype(np.float64).reshape(-1, 3).copy()
            put_rows(image, v.pixels, r * problem.peak + np.take(image, v.pixels, axis=0))
            lossy = v.encoding.compression_variance(image.reshape(v.target.shape)).reshape(-1, 3)
            q = q + np.take(lossy, v.pixels, axis=0) / problem.peak**2
        put_rows(f.reshape(-1, 3), local, q if every else np.where(v.weight > 0, q, 0))
        floors.append(f)
    return verdict(values, [near for _, near in layout], floors, peak=problem.peak, eps=eps, robust=robust,
                   tolerance=tolerance)


def _unidentifiable(names, theta, jtj, rss, m, peak, model: Model, rss_diffuse=np.inf) -> tuple[dict, list[int]]:
    """Reasons, by parameter name, for those the data do not pin down, and the parameters of
    the one covariance that `diagnose` reports (and the rs ~ 0 rule reads).

    The rs ~ 0 rule: h has no effect when every rs coefficient is 0; when each one's 95%
    interval from that covariance (h included, as a nuisance) reaches 0; or when the specular
    term lowers the RSS by less than BIC's price of its parameters (`(n_rs + 1) ln m` in units
    of `s^2`), i.e. the image holds no evidence of a highlight: a noise-only "highlight" can
    fit a few pixels with a large h and an rs whose interval misses 0. h then stays in the
    covariance, so that the reported rs intervals are those the rule read; its own standard
    error is reported infinite.
    """
    reasons: dict = {}
    k = len(names)
    spec = [i for i, n in enumerate(names) if n.startswith("rs")]
    if model.has_h and peak < NO_HIGHLIGHT:
        for i in spec + [k - 1]:
            reasons[names[i]] = "no highlight in view"
    if model.has_h and "h" not in reasons and np.all(theta[spec] <= 1e-9 * max(np.max(theta[:-1]), 1e-300)):
        reasons["h"] = "rs ~ 0: h has no effect (rs = 0)"
    d = np.sqrt(np.maximum(np.diag(jtj), 0))
    for i in range(k):
        if names[i] not in reasons and d[i] <= 1e-12 * max(d.max(), 1e-300):
            reasons[names[i]] = "no effect on the image"
    while True:
        keep = [i for i in range(k) if names[i] not in reasons]
        if len(keep) < 2:
            break
        sub = jtj[np.ix_(keep, keep)]
        dd = np.sqrt(np.diag(sub))
        corr = sub / np.outer(dd, dd)
        eig = np.linalg.eigvalsh(corr)
        try:
            # Rounding can make the inverse of a singular matrix indefinite: take magnitudes.
            vif = np.abs(np.diag(np.linalg.inv(corr)))
        except np.linalg.LinAlgError:
            vif = np.full(len(keep), np.inf)
        if np.all(np.isfinite(vif)) and vif.max() < MAX_VIF and eig[0] > eig[-1] / MAX_VIF:
            break
        worst = int(np.argmax(np.where(np.isfinite(vif), vif, np.inf)))
        c = np.abs(corr[worst]).copy()
        c[worst] = -1
        other = int(np.argmax(c))
        # Both sides of a confounded pair are unknown: neither is reported as a confident number.
        a, b = names[keep[worst]], names[keep[other]]
        reasons[a] = f"confounded with {b} (|correlation| {c[other]:.6f})"
        reasons[b] = f"confounded with {a} (|correlation| {c[other]:.6f})"
    keep = [i for i in range(k) if names[i] not in reasons]
    if model.has_h and (k - 1) in keep and all(i in keep for i in spec):
        cov = _covariance(jtj, rss, m, keep)
        if cov is not None:
            se = np.sqrt(np.maximum(np.diag(cov), 0))
            s2 = rss / max(m - k, 1)
            if all(theta[i] < Z95 * se[keep.index(i)] for i in spec):
                reasons["h"] = "rs ~ 0: h has no effect (the 95% interval of rs includes 0)"
            elif s2 > 0 and (rss_diffuse - rss) / s2 < (len(spec) + 1) * np.log(m):
                reasons["h"] = (f"rs ~ 0: h has no effect (the specular term lowers the RSS by"
                                f" {(rss_diffuse - rss) / s2:.3g} s^2, less than BIC's {(len(spec) + 1) * np.log(m):.3g})")
    return reasons, keep


def _covariance(jtj, rss, m, keep):
    """`s^2 (J^T J)^-1` over `keep`, inverted with unit-normalised columns (a column can be tiny: h's when rs ~ 0)."""
    if not keep:
        return None
    sub = jtj[np.ix_(keep, keep)]
    d = np.sqrt(np.diag(sub))
    if not np.all(d > 0):
        return None
    s2 = rss / max(m - len(keep), 1)
    try:
        return s2 * np.linalg.inv(sub / np.outer(d, d)) / np.outer(d, d)
    except np.linalg.LinAlgError:
        return None


def in_range(theta, model: Model, problem) -> str:
    """Why the physical parameters `theta` (in the target's units) are outside the model's range (`FitResult`),
    or "" if they are inside it."""
    theta = np.asarray(theta, np.float64)
    if model.has_h and theta[-1] > H_DIVERGED:  # (h >= 1 by construction)
        return (f"h diverged to {theta[-1]:.3g}, outside the model's range [1, {H_DIVERGED:g}]: the specular term"
                " vanished from the model (a flat valley, not a minimum); a target with no highlight needs"
                " model='diffuse' (or 'auto'); otherwise start closer (init=) or use several starts (starts=)")
    scenes = [v.scene for v in problem.views]
    ambient = np.max([np.asarray(s.ambient, np.float64) for s in scenes], axis=0)  # (3,)
    light = np.max([_brightest(s) for s in scenes], axis=0)  # (3,)
    n = model.num_linear
    coefficients = (model.tie_matrix(np.float64) @ theta[:n]).reshape(3, 3)  # rows ra, rd, rs; columns RGB
    heights = coefficients * np.stack([ambient, light, light])
    ratio = heights / problem.peak
    if np.all(ratio <= COEFFICIENT_RANGE):
        return ""
    kind, channel = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    free = model.tie[3 * kind + channel]  # the model's coefficient behind that channel
    lit = "the ambient light" if kind == 0 else "the brightest light"
    hint = ("a target with no highlight needs model='diffuse' (or 'auto'); otherwise start closer (init=) or use"
            " several starts (starts=)") if kind == 2 else "check the scene's light intensities and ambient"
    return (f"{model.linear_names[free]} = {theta[free]:.3g} is outside the model's range: lit head-on by {lit} it"
            f" would be {ratio[kind, channel]:.3g} times the target's peak (at most {COEFFICIENT_RANGE:g}); {hint}")


def _brightest(scene) -> np.ndarray:
    """The most light `(3,)` any light brings to the mesh: its intensity times its largest falloff over the
    vertices (no falloff: the intensity)."""
    intensity = np.asarray(scene.lights.intensity, np.float64)  # (M, 3)
    attenuation = np.asarray(scene.lights.attenuation, np.float64)
    if np.all(attenuation == (1.0, 0.0, 0.0)):
        return np.max(intensity, axis=0)
    v = np.asarray(scene.mesh.vertices, np.float64)
    d = np.linalg.norm(np.asarray(scene.lights.position, np.float64)[:, None] - v[None], axis=-1)  # (M, V)
    reach = 1 / (attenuation[:, :1] + attenuation[:, 1:2] * d + attenuation[:, 2:] * d**2)
    return np.max(intensity * np.max(reach, axis=1)[:, None], axis=0)


def stationarity(out, model: Model, problem, ignore=()) -> str:
    """Why the solution is not a (KKT) minimum, or "" if it is.

    At a minimum of `0.5 |r|^2` the residual is orthogonal to every Jacobian column, except
    for a parameter held at its bound (a coefficient at 0, h at 1) by a gradient pointing out
    of the feasible set. Solvers can stall where this fails, most often at h = 1 or h huge,
    where the softplus flattens the loss. The test is scale-free: the cosine between the
    residual and each column. Parameters in `ignore` (those the image does not pin down, e.g.
    h when rs ~ 0) are not tested for the cosine: the loss along them is flat within the noise;
    `in_range` holds every parameter, those included, inside the model's range (a run-away start
    on a specular-free target once reported h = 3e5, rs = 6e83 as a success). With a robust
    loss, `r` is its residual `sign(r) sqrt(2 rho(r))` and the columns its Jacobian's
    (`Solved.loss_normal`): the least-squares gradient is not zero at a robust minimum (every
    noisy robust fit was once reported stopped away from one).
    """
    theta = np.asarray(out.theta, np.float64)
    dtype = np.asarray(problem.target).dtype
    rss = float(out.rss)
    scale = problem.peak / problem.scale  # the largest counted target value, in the solve's units
    if not np.sqrt(rss / max(problem.num_residuals, 1)) > 1e3 * np.finfo(dtype).eps * scale:
        return ""  # an exact fit: the residual is rounding noise
    g, jtj = np.asarray(out.grad, np.float64), np.asarray(out.jtj, np.float64)
    if getattr(out, "loss_normal", None) is not None:  # a robust loss: the gradient of its own residuals
        jtj, g = (np.asarray(x, np.float64) for x in out.loss_normal)
        rss = 2 * float(out.loss)
    d = np.sqrt(np.maximum(np.diag(jtj), 0))
    cos = np.where(d > 0, np.abs(g) / np.maximum(d * np.sqrt(rss), 1e-300), 0)
    n = model.num_linear
    lower = theta[:n] <= 1e-6 * max(theta[:n].max(), 1e-300)
    if model.has_h:
        lower = np.append(lower, theta[-1] - 1 <= 1e-6)
    tol, step_tol = (1e-5, 1e-6) if dtype == np.float64 else (1e-2, 1e-3)
    # A residual not orthogonal to a column only matters if a Gauss-Newton step would still
    # move that parameter noticeably (a fit stopped a hair short of an exact solution is fine).
    safe = np.where(d > 0, d, 1)
    step = np.linalg.lstsq(jtj / np.outer(safe, safe), g / safe, rcond=1e-10)[0] / safe
    size = np.maximum(np.abs(theta), 1e-3 * max(np.abs(theta[:n]).max(), 1e-300))
    bad = (cos > tol) & ~(lower & (g > 0)) & (np.abs(step) > step_tol * size)
    bad &= ~np.isin(np.arange(len(theta)), list(ignore))
    if not bad.any():
        return ""
    i = int(np.argmax(np.where(bad, cos, -1)))
    where = " at its bound" if lower[i] else ""
    return (f"stopped away from a minimum: the loss still decreases along {model.names[i]}{where}"
            f" (cosine {cos[i]:.2g} between residual and its Jacobian column); try another start (init= or starts=)")


def diagnose(out, model: Model, problem, *, cfg, compile_seconds, run_seconds, setup_seconds, converged, message,
             rtol=0.0, tolerance=DEFAULT_TOLERANCE) -> FitResult:
    """The `FitResult` of a solve's output `out` (`fitting._fit.Solved`, host values); `converged`: optimistix's verdict."""
    names = model.names
    k = len(names)
    theta = np.asarray(out.theta, np.float64)
    jtj = np.asarray(out.jtj, np.float64)
    rss, m = float(out.rss), problem.num_residuals
    finite = bool(np.all(np.isfinite(theta)))
    success = converged and finite
    unit = np.r_[np.full(model.num_linear, problem.scale), np.ones(k - model.num_linear)]  # solve -> target units
    if finite:
        rss_diffuse = diffuse_rss(model, theta, jtj, out.grad, rss) if model.has_h else np.inf
        reasons, cov_keep = _unidentifiable(names, theta, jtj, rss, m, float(out.peak), model, rss_diffuse)
    else:
        reasons, cov_keep = {n: "fit failed" for n in names}, []
    if not finite:
        message = (message + "; " if message else "") + "the solve produced non-finite parameters"
    elif success:
        # Identifiable or not, every parameter inside the model's range (in the target's units), then a minimum.
        stalled = (in_range(theta * unit, model, problem)
                   or stationarity(out, model, problem, ignore=[i for i in range(k) if names[i] in reasons]))
        success, message = not stalled, stalled or message
    cov = _covariance(jtj, rss, m, cov_keep)
    keep = [i for i in cov_keep if names[i] not in reasons]
    stderr = np.full(k, np.inf)
    corr = np.full((k, k), np.nan)
    if cov is not None:
        se = np.sqrt(np.maximum(np.diag(cov), 0))
        with np.errstate(invalid="ignore", divide="ignore"):
            c = cov / np.outer(se, se)
        pos = [cov_keep.index(i) for i in keep]
        stderr[keep] = se[pos]
        corr[np.ix_(keep, keep)] = c[np.ix_(pos, pos)]
    np.fill_diagonal(corr, 1.0)
    d = np.sqrt(np.maximum(np.diag(jtj), 0))
    with np.errstate(invalid="ignore", divide="ignore"):
        sv = np.linalg.svd(jtj / np.outer(d, d), compute_uv=False) if np.all(d > 0) and finite else np.array([1.0, 0.0])
    cond = float(np.sqrt(sv[0] / sv[-1])) if sv[-1] > 0 else float("inf")
    fitted, stats = None, {}
    if finite:
        rows = np.asarray(out.fitted, np.float64)
        fitted = rows[: sum(v.pixels.size for v in problem.views)] * problem.scale
        stats = _goodness(fitted, problem, eps=problem.resolution(rtol), robust=cfg.get("loss", "l2") != "l2",
                          tolerance=tolerance)
    warnings: tuple = ()
    if stats.get("explained") is False:
        warnings = (misfit_message(stats, cfg["model"], cfg),)
        if success:
            success, message = False, warnings[0]
    # Everything above is in the units of the solve (target / scale): scale back.
    theta, stderr = theta * unit, stderr * unit
    rmse = float(np.sqrt(rss / max(m, 1)) * problem.scale)
    with np.errstate(over="ignore"):  # a loss of 1e200-sized targets leaves float64: inf
        loss = float(np.float64(out.loss) * np.float64(problem.scale) ** 2)
    material = model.material(np.where(np.isfinite(theta), np.maximum(theta, 0), 0)) if finite else None
    views = problem.views
    return FitResult(
        material=material,
        params={n: float(v) for n, v in zip(names, theta)},
        stderr={n: float(v) for n, v in zip(names, stderr)},
        success=success,
        message=message,
        num_steps=int(out.steps),
        loss=loss,
        rmse=rmse,
        num_residuals=m,
        correlation=corr,
        condition_number=cond,
        identifiable={n: n not in reasons for n in names},
        reasons=reasons,
        masked_saturated=sum(v.saturated for v in views),
        masked_nonfinite=sum(v.nonfinite for v in views),
        masked_edges=sum(v.edges for v in views),
        model=cfg["model"],
        solver=cfg["solver"],
        options=cfg,
        compile_seconds=compile_seconds,
        run_seconds=run_seconds,
        setup_seconds=setup_seconds,
        warnings=warnings,
        **{k: v for k, v in stats.items()},
        _views=tuple(replace(v, scene=None) for v in problem.views),
        _fitted=fitted,
    )


def failure(message: str, options: dict) -> FitResult:
    """A `FitResult` for a fit that could not run: `success=False`, NaN parameters."""
    return FitResult(
        material=None, params={}, stderr={}, success=False, message=message, num_steps=0, loss=float("nan"),
        rmse=float("nan"), num_residuals=0, correlation=np.zeros((0, 0)), condition_number=float("nan"),
        identifiable={}, reasons={}, masked_saturated=0, masked_nonfinite=0, model=str(options.get("model", "gray")),
        solver=str(options.get("solver", "lm")), options={}, compile_seconds=0.0, run_seconds=0.0,
        setup_seconds=0.0,
    )

