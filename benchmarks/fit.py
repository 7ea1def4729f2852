"""The fit benchmark: every `fitting.fit` solver beside scipy and Adam, error against time.

Problems are noise-free renders of the bundled sphere and Spot with the default scene's
camera and lights; the error of a fit is the largest relative error of its parameters.
Peers in the same run:

- `scipy.optimize.least_squares` (trf, 2-point finite differences, bounds ra, rd, rs >= 0,
  h >= 1) on a numpy implementation of the same image model, `I = A ra + D rd + rs sum_j
  C_j B_j^h` per channel, with the rasterisation and geometric terms precomputed by
  `fitting._problem.build_problem` (so scipy gets the same head start as our solvers);
- Adam (optax) on `diffphong.render` itself, parameters in log space, a jitted loss and
  gradient per step, as PyTorch3D and nvdiffrast users fit materials.

The speed-accuracy front runs each method at step budgets 1, 2, 4, ... (`max_steps` for ours,
`max_nfev` for scipy, every step for Adam), all from the same start; each budget of ours is a
separate compilation, so run time and compile time are reported apart.
"""

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

from ._common import REPO, SHARED, Level, Progress, measure

TRUTH = {
    "gray": dict(ra=0.25, rd=0.6, rs=0.5, h=35.0),
    "rgb": dict(ra=(0.2, 0.25, 0.3), rd=(0.7, 0.45, 0.3), rs=(0.6, 0.5, 0.4), h=35.0),
}
INIT = dict(ra=0.5, rd=0.5, rs=0.5, h=9.0)
ADAM_LR, ADAM_DECAY = 0.05, 0.1  # lr * ADAM_DECAY ** (step / 1000), tuned on the sphere at 256²
TARGETS = (1e-4, 1e-6)


def default_scene(size: int, mesh: str = "sphere", dtype=np.float64):
    """The bundled default scene (data/scenes/default.toml) at `size`², with the sphere or Spot."""
    import diffphong as dp

    if mesh == "sphere":
        m = dp.load_mesh(REPO / "data" / "meshes" / "sphere.obj")
    else:
        m = dp.load_mesh(SHARED / "spot.obj").normalized()
    f = lambda x: np.asarray(x, dtype)  # noqa: E731
    m = dp.Mesh(f(m.vertices), np.asarray(m.faces), f(m.vertex_normals))
    camera = dp.Camera(f((0.0, 0.8, 3.2)), f((0, 0, 0)), f((0, 1, 0)), f(40.0), size, size)
    lights = dp.PointLights(f([[2.5, 2.5, 3.5], [-3.0, 0.5, 1.5]]), f([[1.0, 0.85, 0.7], [0.25, 0.3, 0.45]]))
    return dp.Scene(m, camera, lights, f(0.1))


def material(values: dict, dtype=np.float64):
    import diffphong as dp

    return dp.Material(**{k: np.asarray(v, dtype) for k, v in values.items()})


def truth_params(model: str) -> dict:
    from fitting._model import get_model

    mdl = get_model(model)
    return dict(zip(mdl.names, mdl.theta_from_material(material(TRUTH[model]))))


def rel_error(params, truth: dict) -> float:
    """Largest relative parameter error; `params` is a dict by name or a vector in `truth`'s order."""
    p = np.asarray([params[k] for k in truth] if isinstance(params, dict) else params, np.float64)
    t = np.asarray(list(truth.values()), np.float64)
    err = np.max(np.abs(p - t) / np.abs(t))
    return float(err) if np.isfinite(err) else float("inf")


class Problem:
    """A noise-free target with its scene, truth and options."""

    def __init__(self, mesh: str, size: int, model: str, shading: str, dtype: str):
        import diffphong as dp

        self.mesh, self.size, self.model, self.shading, self.dtype = mesh, size, model, shading, dtype
        np_dtype = np.float32 if dtype == "float32" else np.float64
        self.scene = default_scene(size, mesh, np_dtype)
        self.target = np.asarray(dp.render(self.scene, material(TRUTH[model], np_dtype), shading=shading))
        self.truth = truth_params(model)
        self.options = dict(shading=shading, model=model)

    def row(self, **kw) -> dict:
        return {"bench": "fit", "scene": self.mesh, "size": self.size, "pixels": self.size**2, "model": self.model,
                "shading": self.shading, "dtype": self.dtype, **kw}


def ours(p: Problem, solver: str, max_steps: int, repeats: int, init=INIT, budget_s: float = 2.0) -> dict:
    """Fit once to compile, then up to `repeats` times (fewer past `budget_s`); median solve time, setup apart."""
    import diffphong as dp
    import fitting

    kw = dict(p.options, solver=solver, max_steps=max_steps, throw=False,
              init=None if init is None else dp.Material(**init))
    first = fitting.fit(p.target, p.scene, **kw)
    runs: list = []
    while len(runs) < repeats and (len(runs) < 1 or sum(r.run_seconds + r.setup_seconds for r in runs) < budget_s):
        runs.append(fitting.fit(p.target, p.scene, **kw))
    times = [r.run_seconds for r in runs]
    return dict(
        method=solver, budget=max_steps, steps=first.num_steps, success=first.success,
        error=rel_error(first.params, p.truth), median_s=float(np.median(times)), min_s=min(times),
        max_s=max(times), repeats=len(times), compile_s=first.compile_seconds,
        setup_s=float(np.median([r.setup_seconds for r in runs])),
        first_s=first.compile_seconds + first.run_seconds + first.setup_seconds,
    )


def numpy_model(p: Problem):
    """`(residual, x0, lower)` of the same weighted image model in numpy, terms precomputed."""
    from fitting._model import get_model
    from fitting._problem import build_problem

    problem = build_problem(p.target, p.scene, shading=p.shading, specular="phong", interpolation="perspective",
                            two_sided=False, mask=None, weights=None)
    keep = np.asarray(problem.weight).max(axis=1) > 0
    t = problem.terms
    a, d = (np.asarray(x, np.float64)[:, keep].T for x in (t.ambient, t.diffuse))  # terms are (3, P): to rows
    c, b = (np.asarray(x, np.float64)[..., keep] for x in (t.coef, t.base))
    target = np.asarray(problem.target, np.float64)[keep]
    sqrt_w = np.sqrt(np.asarray(problem.weight, np.float64)[keep])
    mdl = get_model(p.model)
    tie, n = mdl.tie_matrix(np.float64), mdl.num_linear

    def residual(theta):
        k = (tie @ theta[:n]).reshape(3, 3)
        image = a * k[0] + d * k[1] + k[2] * np.einsum("jcp,jp->pc", c, b ** theta[-1])
        return (sqrt_w * (image - target)).ravel()

    x0 = mdl.theta_from_material(material(INIT))
    lower = np.zeros(x0.shape)
    lower[-1] = 1.0
    return residual, x0, lower


def scipy_fit(p: Problem, residual, x0, lower, max_nfev: int, level: Level) -> dict:
    from scipy.optimize import least_squares

    def solve():
        return least_squares(residual, x0, jac="2-point", method="trf", bounds=(lower, np.inf),
                             ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=max_nfev)

    result = solve()
    t = measure(solve, max(level.repeats // 2, 1), level.budget_s)
    return dict(method="scipy-trf", budget=max_nfev, steps=int(result.nfev), jacobians=int(result.njev),
                success=bool(result.status > 0), error=rel_error(result.x, p.truth), **t)


def _adam():
    """optax's Adam with an exponentially decaying rate; the same update written out where optax is absent."""
    try:
        import optax

        return optax.adam(optax.exponential_decay(ADAM_LR, 1000, ADAM_DECAY))
    except ImportError:
        pass
    import jax.numpy as jnp

    class Adam:
        b1, b2, eps = 0.9, 0.999, 1e-8

        def init(self, y):
            return jnp.zeros_like(y), jnp.zeros_like(y), jnp.zeros((), jnp.int32)

        def update(self, grad, state, y):
            m, v, t = state
            t = t + 1
            m = self.b1 * m + (1 - self.b1) * grad
            v = self.b2 * v + (1 - self.b2) * grad**2
            m_hat, v_hat = m / (1 - self.b1**t), v / (1 - self.b2**t)
            lr = ADAM_LR * ADAM_DECAY ** ((t - 1) / 1000)
            return -lr * m_hat / (jnp.sqrt(v_hat) + self.eps), (m, v, t)

    return Adam()


def adam_trajectory(p: Problem, seconds: float, stop: float):
    """Adam on `render` until `stop` error or `seconds`: `(compile_s, [(step, time_s, error)])`."""
    import jax
    import jax.numpy as jnp

    import diffphong as dp
    from fitting._model import get_model

    mdl = get_model(p.model)
    n = mdl.num_linear
    dtype = p.target.dtype
    target = jnp.asarray(p.target)
    scene = p.scene

    def material_of(y):
        e = jnp.exp(y)
        k = mdl.coefficients(e[:n])
        return dp.Material(k[0], k[1], k[2], e[-1])

    def loss(y):
        return jnp.mean((dp.render(scene, material_of(y), shading=p.shading) - target) ** 2)

    opt = _adam()

    @jax.jit
    def step(y, state):
        value, grad = jax.value_and_grad(loss)(y)
        updates, state = opt.update(grad, state, y)
        return y + updates, state, value

    y0 = jnp.asarray(np.log(mdl.theta_from_material(material(INIT))), dtype)
    start = time.perf_counter()
    jax.block_until_ready(step(y0, opt.init(y0)))
    compile_s = time.perf_counter() - start
    y, state = y0, opt.init(y0)
    out = []
    start = time.perf_counter()
    for i in range(1, 1_000_000):
        y, state, _ = step(y, state)
        err = rel_error(np.exp(np.asarray(y, np.float64)), p.truth)  # the host read waits for the step
        elapsed = time.perf_counter() - start
        out.append((i, elapsed, err))
        if err <= stop or elapsed > seconds or not np.isfinite(err):
            break
    return compile_s, out


def first_below(points, target: float):
    """The first `(time, budget)` of a front whose error is at most `target`, else `(nan, nan)`."""
    for t, budget, err in points:
        if err <= target:
            return t, budget
    return float("nan"), float("nan")


def _adam_rows(p: Problem, compile_s: float, trajectory, bench: str) -> list[dict]:
    rows = []
    marks = {2**k for k in range(24)} | {len(trajectory)}
    for target in TARGETS:
        hit = next((s for s, _, e in trajectory if e <= target), None)
        if hit is not None:
            marks.add(hit)
    for step, t, err in trajectory:
        if step in marks:
            rows.append(p.row(bench=bench, method="adam", budget=step, steps=step, error=err, median_s=t,
                              compile_s=compile_s, repeats=1))
    return rows


def front(level: Level, rows: list[dict], notes: list[str], progress: Progress) -> Problem:
    """Error against time at the front's size for every method, from the same start."""
    p = Problem("sphere", level.fit_size, "gray", "phong", "float64")
    for solver in level.solvers:
        budgets = level.budgets + ((256, 512) if solver == "bfgs" and level.name == "full" else ())
        for budget in budgets:
            r = ours(p, solver, budget, level.repeats)
            rows.append(p.row(**r))
            progress.step(f"front {solver} {budget}")
            if r["success"]:  # converged before the budget: larger budgets give the same answer
                break
    residual, x0, lower = numpy_model(p)
    for budget in (1, 2, 4, 8, 16, 32, 64, 128, 256) if level.name != "smoke" else (2, 64):
        r = scipy_fit(p, residual, x0, lower, budget, level)
        rows.append(p.row(**r))
        if r["success"]:
            break
    progress.step("front scipy")
    compile_s, trajectory = adam_trajectory(p, level.adam_seconds, TARGETS[-1])
    rows.extend(_adam_rows(p, compile_s, trajectory, "fit"))
    progress.step("front adam")
    return p


def sizes(level: Level, rows: list[dict], notes: list[str], progress: Progress) -> None:
    """Time to reach 1e-4 against image size: each method at the smallest budget that gets there."""
    fit_rows = [r for r in rows if r.get("bench") == "fit"]
    goal = TARGETS[0]
    for size in level.fit_sizes:
        p = Problem("sphere", size, "gray", "phong", "float64")
        for solver in level.solvers:
            points = [(r["median_s"], r["budget"], r["error"]) for r in fit_rows if r["method"] == solver]
            _, budget = first_below(points, goal)
            if not np.isfinite(budget):
                notes.append(f"{solver} did not reach {goal:g} on the front; no time-to-{goal:g} against size.")
                break
            budget = int(budget)
            while True:
                r = ours(p, solver, budget, level.repeats)
                if r["error"] <= goal or r["success"] or budget >= 512:
                    break
                budget *= 2
            rows.append(p.row(**dict(r, bench="fit-size", reached=r["error"] <= goal)))
            progress.step(f"size {size} {solver}")
        residual, x0, lower = numpy_model(p)
        budget = 1
        while True:
            r = scipy_fit(p, residual, x0, lower, budget, level)
            if r["error"] <= goal or r["success"] or budget >= 256:
                break
            budget *= 2
        rows.append(p.row(**dict(r, bench="fit-size", reached=r["error"] <= goal)))
        compile_s, trajectory = adam_trajectory(p, level.adam_seconds, goal)
        step, t, err = trajectory[-1]
        rows.append(p.row(bench="fit-size", method="adam", budget=step, steps=step, error=err, median_s=t,
                          compile_s=compile_s, repeats=1, reached=err <= goal))
        if err > goal:
            notes.append(f"Adam at {size}² stopped at its {level.adam_seconds:g} s limit with error {err:.2g} "
                         f"(> {goal:g}) after {step} steps: its time to {goal:g} there is a lower bound.")
        progress.step(f"size {size} peers")


def matrix(level: Level, rows: list[dict], notes: list[str], progress: Progress) -> None:
    """The default fit (LM from the grid start, default tolerances) over meshes, models, shadings, dtypes."""
    for mesh in level.matrix_meshes:
        if mesh == "spot" and not (SHARED / "spot.obj").exists():
            notes.append(f"Spot was skipped: {SHARED / 'spot.obj'} is not present.")
            continue
        for size in level.matrix_sizes:
            for model in level.matrix_models:
                for shading in level.matrix_shadings:
                    for dtype in level.matrix_dtypes:
                        p = Problem(mesh, size, model, shading, dtype)
                        r = ours(p, "lm", 256, min(level.repeats, 3), init=None, budget_s=level.budget_s)
                        rows.append(p.row(**dict(r, bench="fit-matrix")))
                        progress.step(f"{mesh} {size} {model} {shading} {dtype}")


def per_iteration(level: Level, p: Problem, rows: list[dict]) -> None:
    """One forward shading evaluation (from fragments, and from the fit's precomputed terms)."""
    import jax

    import diffphong as dp
    from fitting._model import get_model, predict
    from fitting._problem import build_problem
    from fitting._tiles import tile_rows

    mat = material(TRUTH["gray"])
    fragments = dp.rasterize(p.scene)
    t = measure(lambda: dp.shade(fragments, p.scene, mat, shading=p.shading).block_until_ready(), level.repeats, level.budget_s)
    rows.append(p.row(bench="eval", method="shade", **t))
    problem = build_problem(p.target, p.scene, shading=p.shading, specular="phong", interpolation="perspective",
                            two_sided=False, mask=None, weights=None)
    mdl = get_model("gray")
    theta = jax.numpy.asarray(list(p.truth.values()))
    fn = jax.jit(lambda th, terms: predict(mdl, terms, th))
    t = measure(lambda: fn(theta, problem.terms).block_until_ready(), level.repeats, level.budget_s)
    rows.append(p.row(bench="eval", method="predict", fit_rows=problem.rows, **t))
    j = problem.terms.base.shape[0]
    # An lm step reads the tiles that hold rows (fitting._tiles), not the whole class's buffer.
    worked = int(problem.terms.tiles) * tile_rows(problem.rows) if problem.terms.tiles is not None else problem.rows
    rows.append(p.row(bench="bytes", method="shade", bytes=p.size**2 * (4 + 24 + 24)))
    rows.append(p.row(bench="bytes", method="lm-iteration", bytes=worked * (3 + 3 + 3 * j + j + 3 + 3) * 8))


def bandwidth(level: Level, rows: list[dict]) -> None:
    """The machine's memory bandwidth: a large numpy copy (read + write)."""
    src = np.ones(level.bandwidth_mb * 2**20 // 8)
    dst = np.empty_like(src)
    t = measure(lambda: np.copyto(dst, src), level.repeats, level.budget_s)
    rows.append(dict(bench="bandwidth", method="numpy copy", bytes=2 * src.nbytes,
                     bytes_per_s=2 * src.nbytes / t["median_s"], **t))


_CHILD = """
import json, resource, sys, time
t0 = time.perf_counter()
def peak_kb():
    # VmHWM starts afresh at exec; ru_maxrss would inherit the parent's peak across fork.
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
import numpy as np, jax
jax.config.update("jax_enable_x64", True)
import diffphong as dp, fitting
from benchmarks.fit import default_scene
t1 = time.perf_counter()
size, model = int(sys.argv[2]), sys.argv[3]
scene, target = default_scene(size), np.load(sys.argv[1])
before = peak_kb()
t2 = time.perf_counter()
r = fitting.fit(target, scene, shading="phong", model=model)
t3 = time.perf_counter()
print(json.dumps(dict(import_s=t1 - t0, fit_s=t3 - t2, compile_s=r.compile_seconds, run_s=r.run_seconds,
    setup_s=r.setup_seconds, success=r.success, steps=r.num_steps,
    rss_before_kb=before, rss_peak_kb=peak_kb())))
"""


def _child(target_path, size: int, model: str, cache: str | None) -> dict:
    env = dict(os.environ)
    for key in ("JAX_COMPILATION_CACHE_DIR", "JAX_ENABLE_COMPILATION_CACHE", "DIFFPHONG_COMPILATION_CACHE", "DIFFPHONG_CACHE_DIR"):
        env.pop(key, None)
    if cache is None:
        env.update(JAX_ENABLE_COMPILATION_CACHE="false", DIFFPHONG_COMPILATION_CACHE="0")
    else:  # the project's own default cache (diffphong._cache), in a fresh folder
        env.update(DIFFPHONG_CACHE_DIR=cache)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", _CHILD, str(target_path), str(size), model], env=env,
                          capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "child failed")
    return dict(json.loads(done.stdout.strip().splitlines()[-1]), process_s=wall)


def fresh_processes(rows: list[dict], notes: list[str]) -> None:
    """Cold first fit (256², gray) without and with the persistent compilation cache; peak memory at 1024² rgb."""

    import diffphong as dp
    import fitting  # noqa: F401  (the project would enable the cache on import)

    if not hasattr(dp, "enable_compilation_cache"):
        notes.append("The project does not enable JAX's persistent compilation cache by default: the "
                     "'persistent cache' row then runs without one.")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for size, model in ((256, "gray"), (1024, "rgb")):
            scene = default_scene(size)
            np.save(tmp / f"{size}.npy", np.asarray(dp.render(scene, material(TRUTH[model]), shading="phong")))
        try:
            cold = _child(tmp / "256.npy", 256, "gray", None)
            rows.append(dict(bench="cold", method="no cache", size=256, model="gray", **cold))
            _child(tmp / "256.npy", 256, "gray", str(tmp / "cache"))  # fills the cache
            warm = [_child(tmp / "256.npy", 256, "gray", str(tmp / "cache")) for _ in range(2)]
            best = min(warm, key=lambda r: r["fit_s"])
            rows.append(dict(bench="cold", method="persistent cache", size=256, model="gray", **best))
            big = _child(tmp / "1024.npy", 1024, "rgb", None)
            rows.append(dict(bench="memory", method="lm", size=1024, model="rgb", **big))
        except (RuntimeError, subprocess.TimeoutExpired) as e:
            notes.append(f"A fresh-process run failed: {e}")


def run(level: Level, rows: list[dict], notes: list[str]) -> None:
    n_front = len(level.solvers) * len(level.budgets) + 2
    n_sizes = len(level.fit_sizes) * (len(level.solvers) + 1)
    n_matrix = (len(level.matrix_meshes) * len(level.matrix_sizes) * len(level.matrix_models)
                * len(level.matrix_shadings) * len(level.matrix_dtypes))
    progress = Progress(n_front + n_sizes + n_matrix, "fit")
    p = front(level, rows, notes, progress)
    per_iteration(level, p, rows)
    bandwidth(level, rows)
    sizes(level, rows, notes, progress)
    matrix(level, rows, notes, progress)
    progress.close()
    if level.subprocesses:
        fresh_processes(rows, notes)
    else:
        notes.append(f"The fresh-process runs (cold first fit, peak memory) are skipped at level '{level.name}'.")
