"""Model selection: fit no more parameters than the image supports.

`fit(..., model="auto")` fits the ladder `diffuse` (ra, rd: k = 2) -> `rgb-diffuse` (RGB ra,
rd: 6) -> `gray` (ra, rd, rs, h: 4) -> `rgb-white-specular` (8) -> `rgb` (10); `shading="auto"` adds Gouraud and Phong shading
as candidates and `specular="auto"` the Phong and Blinn specular forms. Every candidate is
fitted to the same pixels and scored by

    BIC = m ln(RSS / m) + k ln m        (m = number of residuals that count)

with the root-mean-square residual floored at the rounding level the verdict uses
(`fitting._verdict.ROUNDING` ulps of the peak, in the coarser of the solve's and the
target's own precision, or the solver's `rtol` of it if larger): below it, residuals differ
by rounding, or by where within its tolerance a solve stopped, alone, and on a noise-free
target every model at least as rich as the truth fits to that floor, so it is a tie and the
fewest parameters win.

**The rule:** among the candidates whose fit succeeded, take those within 2 of the smallest
BIC (a difference below 2 is "not worth more than a bare mention") and choose the one with the
fewest parameters; remaining ties go to the smaller BIC. The table of candidates (label, k,
RSS, BIC, chosen) is in `FitResult.candidates` and in `summary()`.

**Cost:** the candidates of one (shading, specular) share one problem (rasterization and
terms, built once); the matte rungs are solved exactly (one NNLS each: `_fit._exact`), and each
rung with h above gray starts from the exact NNLS solution of its own linear coefficients at
the h the rung below found (rgb-white-specular at gray's, rgb at rgb-white-specular's), so only
gray runs the start grid; `init=` or a rung below whose h the image does not pin down falls
back to the usual start. The rungs with h share one solve program, their family's
(`fitting._model.family`). The whole ladder, warm, cost 4.1-4.3 times one `model="rgb"` fit at
256² on the default scene, noise-free and at 1% noise (47-49 ms; `python -m benchmarks.auto_cost`,
2026-12-24). Every rung is fitted, so all their programs are queued in the compile thread when
the ladder starts (`_fit.prefetch_solves`): a first ladder compiles each while the rungs before
it start and run, and so are the NNLS starts of the rungs above gray (`_fit.prefetch_starts`). A
first `fit` of the default scene in a fresh process took 3.22 s at 256² and 4.74 s at 1024²,
compiling 10 programs (`python -m benchmarks.first_fit`, medians of 5, 2026-12-24).

**Limits:** BIC assumes independent residuals. Correlated noise (demosaicing, compression,
blur) makes m overstate the information and BIC then over-selects; and the specular-free
model sits on the boundary rs = 0 of the gray model, where the usual asymptotics do not hold
(BIC is then conservative: it keeps the diffuse model unless the highlight is clear). The
rule is validated on held-out pixels in tests/test_select.py.
"""

import time
from dataclasses import replace

import numpy as np

from ._batch import sharing
from ._fit import fit_problem, prefetch_solves, prefetch_starts, solve_rtol
from ._model import get_model
from ._problem import build_problem
from ._progress import stage
from ._result import H_DIVERGED
from ._verdict import ROUNDING

LADDER = ("diffuse", "rgb-diffuse", "gray", "rgb-white-specular", "rgb")
WARM = ("gray", "rgb-white-specular")  # rungs whose h starts the next one
BIC_TIE = 2.0


def bic(rss: float, m: int, k: int) -> float:
    return m * np.log(max(rss, 1e-300) / m) + k * np.log(m)


def _bic_of(rmse: float, m: int, k: int) -> float:
    """`bic` from the rmse (`ln(RSS / m) = 2 ln rmse`), which cannot overflow."""
    return 2 * m * np.log(max(rmse, 1e-300)) + k * np.log(m)


def _why_not(r) -> str:
    """Why a candidate is not eligible, in a few words ("" for a success)."""
    if r.success:
        return ""
    if r.explained is False:
        return f"does not explain the target: structure {r.structure:.3g}, systematic {r.systematic:.2g} of the peak"
    return r.message.split(":")[0] if r.message else "the solve did not converge"


def _no_highlight(candidates: list[dict], chosen: int) -> str:
    """What a user reads when the ladder stops below every specular rung: that, and why."""
    c = candidates[chosen]
    richer = [d for d in candidates if get_model(d["model"]).has_h and d["success"]]
    if not richer:
        return f"no highlight is visible: rs and h were dropped (model {c['model']!r}; no specular candidate succeeded)"
    best = min(richer, key=lambda d: d["bic"])
    return (f"no highlight is visible: rs and h were dropped (model {c['model']!r} chosen by BIC, {c['bic']:.6g},"
            f" over the best specular candidate, {best['label']}, {best['bic']:.6g})")


def choose(candidates: list[dict]) -> int:
    """Index of the chosen candidate under the documented rule."""
    ok = [i for i, c in enumerate(candidates) if c["success"]] or list(range(len(candidates)))
    best = min(candidates[i]["bic"] for i in ok)
    near = [i for i in ok if candidates[i]["bic"] <= best + BIC_TIE]
    return min(near, key=lambda i: (candidates[i]["k"], candidates[i]["bic"]))


def select(targets, scenes, *, model, shading, specular, geometry, options):
    models = LADDER if model == "auto" else (model,)
    shadings = ("gouraud", "phong") if shading == "auto" else (shading,)
    speculars = ("phong", "blinn") if specular == "auto" else (specular,)
    throw = options.pop("throw")
    # The specular form makes no difference without a specular term: diffuse is fitted once per shading.
    total = len(shadings) * sum(get_model(name).has_h or sp == speculars[0] for sp in speculars for name in models)
    candidates, results, setup = [], [], 0.0
    with sharing():  # one rasterization (and terms per option set) for all the candidates
        for sh in shadings:
            for sp in speculars:
                t0 = time.perf_counter()
                problem = build_problem(targets, scenes, shading=sh, specular=sp, **geometry)
                setup += time.perf_counter() - t0
                # The verdict's rounding floor (fitting._result.diagnose's `eps`).
                rtol = solve_rtol(options["solver"], options["rtol"], problem.target.dtype)
                floor = ROUNDING * problem.resolution(rtol) * problem.peak
                below = None  # the rung below's h: its neighbour starts there (no start grid)
                # No specular term: the specular form makes no difference.
                rungs = [name for name in models if get_model(name).has_h or sp == speculars[0]]
                prefetch_solves(problem, rungs, **options)  # every rung is fitted: their solves compile meanwhile
                if options.get("init") is None:  # and the rungs above gray start at the h of the one below
                    prefetch_starts(problem, [b for a, b in zip(rungs, rungs[1:]) if a in WARM])
                for name in rungs:
                    label = name + (f" / {sh}" if len(shadings) > 1 else "") + (f" / {sp}" if len(speculars) > 1 else "")
                    stage(f"{label} ({len(candidates) + 1} of {total})")  # the progress line's, if one is shown
                    labels = dict(shading=sh, specular=sp, interpolation=geometry["interpolation"],
                                  two_sided=geometry["two_sided"], shadows=geometry["shadows"])
                    r = fit_problem(problem, name, labels=labels, throw=False, start_h=below, **options)
                    # Its h, if the image pinned it down (the verdict may still say the model is too simple).
                    if name in WARM and r.identifiable.get("h") and 1 <= r.params["h"] <= H_DIVERGED:
                        below = r.params["h"]
                    k = get_model(name).num_params
                    rss = r.rmse**2 * r.num_residuals
                    candidates.append(dict(label=label, model=name, shading=sh, specular=sp, k=k, rss=rss,
                                           bic=_bic_of(max(r.rmse, floor), r.num_residuals, k), success=r.success, chosen=False,
                                           why=_why_not(r)))
                    results.append(r)
    chosen = choose(candidates)
    candidates[chosen]["chosen"] = True
    # The times are the whole selection's: what every candidate cost (`FitResult.timing`).
    result = replace(results[chosen], candidates=tuple(candidates), setup_seconds=setup,
                     compile_seconds=sum(r.compile_seconds for r in results), run_seconds=sum(r.run_seconds for r in results))
    if not get_model(result.model).has_h and any(get_model(c["model"]).has_h for c in candidates):
        result = replace(result, warnings=result.warnings + (_no_highlight(candidates, chosen),))
    result = replace(result, options={**result.options, "selected_by": "BIC"})
    if throw and not result.success:
        from ._problem import FitError

        raise FitError(f"fit failed: {result.message}")
    return result
