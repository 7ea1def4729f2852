"""A bounded soak: 150 varied small fits in one process keep the program budget, compile per
size class only, and reach a plateau in memory mappings and resident memory."""

import numpy as np

import diffphong as dp
import fitting

from benchmarks import soak
from helpers import CompileCounter


def test_150_varied_fits_stay_within_the_budget_and_plateau():
    meshes = {name: dp.load_mesh(soak.REPO / "diffphong" / "data" / name) for name in soak.MESHES[:1]}
    rng = np.random.default_rng(7)
    made = CompileCounter()
    dp.release_programs()
    base = dp.live_programs()
    samples, failed = [], 0
    for i in range(150):
        d = soak.draw(rng, 64)
        d.update(mesh=soak.MESHES[0], model=("gray", "diffuse")[i % 2], solver="lm",
                 width=int(rng.integers(12, 64)), height=int(rng.integers(12, 64)))
        scene = soak._scene(d, meshes)
        clean = soak.target_of(scene, soak._material(d), d["shading"], d["specular"])
        if not np.any(clean > 0):
            continue
        noise = np.random.default_rng(i).normal(0, 0.01 * float(np.max(clean)), clean.shape) * (clean > 0)
        try:
            r = fitting.fit(clean + noise, scene, shading=d["shading"], specular=d["specular"], model=d["model"])
            failed += not r.success
        except fitting.FitError:  # an object left (nearly) out of the view: nothing to fit
            pass
        assert dp.live_programs() - base <= dp.program_budget()
        if i % 10 == 9:
            samples.append((i + 1, soak._maps(), soak._rss_mb(), made.n))
    # 150 sizes between 12 and 63 pixels a side, 2 models, 2 modes: compiled per size that would be
    # hundreds of programs; per size class (two of pixels, two of rows at most here) a few dozen.
    # (measured: 28 executables, of which 26 by the 20th fit; no fit failed)
    assert samples[-1][3] <= 40, samples[-1]
    assert failed <= 3  # tiny images with 1% noise: one may be judged not explained
    assert samples[-1][3] - next(s for s in samples if s[0] == 50)[3] <= 4  # later sizes: known classes
    at = next(s for s in samples if s[0] == 50)
    assert max(s[1] for s in samples if s[0] >= 50) <= 1.05 * at[1], samples
    assert max(s[2] for s in samples if s[0] >= 50) <= 1.05 * at[2], samples
