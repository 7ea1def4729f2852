"""Lights fitted with the material: `fit(..., free=..., priors=...)`.

The camera's rasterization does not depend on the lights, so it is done once, as for a material fit,
and so are the rows' fragments and (Phong shading) their shading points, normals and view directions
(`_frames`, once per solve); each iteration lights them again with the current lights (the renderer's
own lighting functions, `point_terms` or the per-vertex and per-face geometry) and the solve is one jit-compiled optimistix
Levenberg-Marquardt over the material and the free light parameters together, its Jacobian by
forward-mode derivatives. Cast shadows move with a light but have no derivative: they are held at
the visibility of the current lights during a solve and computed again between solves, until they
no longer change at any counted row (at most `SHADOW_ROUNDS` solves, and a last one). While they move,
the pixels they move over had the wrong visibility in the last solve, and their residuals (a light's
whole term) hold the lights back: the next solve weighs each row down by its residual in the last
(Cauchy weights, `_outlying`). Once a solve changes the visibility of at most `EDGE_FLIPS` of the
rows, those rows lie on a shadow's edge and are left out (`options["shadow_edge_rows"]`, counted in
`masked_edges`): weighed down, they would still pull each solve a hair off and flip back and forth.
Once the shadows settle, a last solve weighs every row as given, and its answer is the fit's.

Free parameters (`free`), each of every view's lights (the views must share one lighting):

- `"lights[i].position"`: light i's position, 3 numbers; `"lights.position"`: every light's.
- `"lights[i].intensity"`: light i's intensity `Ii`, one number where the scene gives it white
  (its three channels equal) and RGB otherwise; `"lights.intensity"`: every light's.
- `"ambient"`: the ambient `Ia`, white or RGB as the scene gives it.

A prior `value +- sigma` on a free parameter enters as the residual rows
`(p - value) / sigma * noise`, `noise` the target's noise (`FitResult.noise_sigma` of the fit with the
scene's lights, floored at the targets' rounding), so that least squares weighs it as one more
measurement; the standard errors are the square roots of the diagonal of
`(J^T J / s^2 + diag(1 / sigma^2))^-1`, `J` the Jacobian of the data residuals in the parameters and
`s^2` their residual variance.

Identifiability: the image depends on `rd Ii` and `rs Ii` and on `ra Ia` only, so when every
light's intensity is free and none has a prior, one common scale of the intensities and of rd and
rs is not determined by any image; nor is the ambient's beside ra. The fit then holds the first such
light's intensity (or the ambient) at its scene value, reports the parameters that scale with it as
not identifiable, names the products that are (`options["identified"]`) and returns
`success=False` with a message saying how to pin the scale (leave one intensity out of `free`, or
give it a prior). A combination the data leave undetermined in any other way (a light's distance
from a target without falloff or highlight, say) shows as a Jacobian direction of negligible
singular value: its parameters are reported not identifiable with infinite standard errors.
"""

import re
import time
from dataclasses import dataclass, replace
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
from diffphong import jit
from diffphong.lighting import front_facing, pixel_fragments, point_frame, point_terms, specular_sum_and_derivative

from ._linear import products
from ._model import get_model, softplus, softplus_inverse
from ._problem import FitError, _rasterized, _row_layout, build_problem, visibility_at
from ._result import FitResult, _goodness
from ._terms import pixel_terms, scene_geometry
from ._tiles import over_tiles, rows_slice, tile_rows, untile
from ._verdict import misfit_message

SHADOW_ROUNDS = 8
# A solve after which at most this share of the counted rows changes visibility: the shadows have all
# but settled, and those rows, on a shadow's edge, are left out (`fit_free`).
EDGE_FLIPS = 0.01
PRIOR_FLOOR = 1e-6  # the least noise, relative to the target's peak, by which priors' rows are weighed
KINDS = ("position", "intensity")
_NAME = re.compile(r"lights(?:\[(\d+)\])?\.(position|intensity)")
# Singular values of the column-normalised information below this fraction of the largest (times
# the dtype's epsilon over float64's): a direction no image of the scene determines.
_NULL = 1e-10


@dataclass(frozen=True)
class Block:
    """One free parameter group: a light's position (3) or intensity (1 white, 3 RGB), or the ambient."""

    kind: str  # "position", "intensity" or "ambient"
    light: int  # -1 for the ambient
    size: int

    @property
    def name(self) -> str:
        return "ambient" if self.kind == "ambient" else f"lights[{self.light}].{self.kind}"

    @property
    def positive(self) -> bool:
        return self.kind != "position"

    @property
    def names(self) -> tuple[str, ...]:
        if self.size == 1:
            return (self.name,)
        return tuple(f"{self.name}_{c}" for c in ("xyz" if self.kind == "position" else "rgb"))


def _white(x: np.ndarray) -> bool:
    return bool(np.all(x == x[0]))


def _value(block: Block, lights: dp.PointLights, ambient) -> np.ndarray:
    """The block's value in the scene, `(size,)`."""
    if block.kind == "position":
        return np.asarray(lights.position[block.light], np.float64)
    x = np.asarray(ambient if block.kind == "ambient" else lights.intensity[block.light], np.float64)
    return x[:1] if block.size == 1 else x


def _expand(name, num_lights: int, what: str) -> list[tuple[str, int]]:
    """`(kind, light)` pairs a free or prior name stands for; `FitError` naming it otherwise."""
    if not isinstance(name, str):
        raise FitError(f"{what}: parameter names are strings, got {name!r}")
    if name == "ambient":
        return [("ambient", -1)]
    m = _NAME.fullmatch(name)
    if m is None:
        raise FitError(f"{what}: {name!r} is not a scene parameter that can be fitted; expected 'ambient',"
                       " 'lights.position', 'lights.intensity', 'lights[i].position' or 'lights[i].intensity'")
    if m[1] is None:
        return [(m[2], i) for i in range(num_lights)]
    if int(m[1]) >= num_lights:
        raise FitError(f"{what}: {name!r}: the scene has {num_lights} light(s), lights[0] to lights[{num_lights - 1}]")
    return [(m[2], int(m[1]))]


def blocks_of(free, scene: dp.Scene) -> tuple[Block, ...]:
    """The free parameter groups named by `free` (names, or one comma-separated string), in the
    order: each light's position, then intensity, by light; then the ambient."""
    if isinstance(free, str):
        free = [s.strip() for s in free.split(",") if s.strip()]
    lights = scene.lights
    num = int(lights.position.shape[0])
    chosen = set()
    for name in free:
        chosen.update(_expand(name, num, "free"))
    out = []
    for i in range(num):
        if ("position", i) in chosen:
            out.append(Block("position", i, 3))
        if ("intensity", i) in chosen:
            out.append(Block("intensity", i, 1 if _white(np.asarray(lights.intensity[i])) else 3))
    if ("ambient", -1) in chosen:
        out.append(Block("ambient", -1, 1 if _white(np.asarray(scene.ambient)) else 3))
    return tuple(out)


def priors_of(priors, blocks: tuple[Block, ...], scene: dp.Scene) -> dict:
    """`{block name: (mean (size,), sigma (size,))}` from `priors`: a dict of names (as `free`'s) to
    `sigma` or `(value, sigma)` (numbers or arrays of the block's size; the value defaults to the
    scene's). A prior on a parameter that is not free, or a sigma that is not positive and finite,
    is a `FitError` naming it."""
    if priors is None:
        return {}
    if not isinstance(priors, dict):
        raise FitError(f"priors must be a dict of parameter name -> sigma or (value, sigma), got {type(priors).__name__}")
    by_key = {(b.kind, b.light): b for b in blocks}
    out = {}
    for name, spec in priors.items():
        for key in _expand(name, int(scene.lights.position.shape[0]), "priors"):
            block = by_key.get(key)
            if block is None:
                raise FitError(f"priors: {name!r} is not free: add it to free, or drop its prior")
            value, sigma = (spec if isinstance(spec, (tuple, list)) and len(spec) == 2 else (None, spec))
            try:
                sigma = np.broadcast_to(np.asarray(sigma, np.float64), (block.size,)).copy()
                value = (_value(block, scene.lights, scene.ambient) if value is None
                         else np.broadcast_to(np.asarray(value, np.float64), (block.size,)).copy())
            except (TypeError, ValueError) as e:
                raise FitError(f"priors: {name!r}: {e}") from e
            if not np.all(np.isfinite(sigma) & (sigma > 0)):
                raise FitError(f"priors: {name!r}: sigma must be positive and finite, got {sigma.tolist()}")
            if not np.all(np.isfinite(value)) or (block.positive and np.any(value < 0)):
                raise FitError(f"priors: {name!r}: the value must be finite{' and >= 0' if block.positive else ''},"
                               f" got {value.tolist()}")
            out[block.name] = (value, sigma)
    return out


def _full(scene: dp.Scene) -> np.ndarray:
    """The lighting as one vector `(6 M + 3,)`: every position, every RGB intensity, the RGB ambient."""
    lights = scene.lights
    return np.concatenate([np.asarray(lights.position, np.float64).reshape(-1),
                           np.asarray(lights.intensity, np.float64).reshape(-1), np.asarray(scene.ambient, np.float64)])


def _slots(block: Block, num_lights: int) -> np.ndarray:
    """The block's components' indices in `_full`'s vector (3 for a white intensity: the one value's)."""
    at = {"position": 3 * block.light, "intensity": 3 * num_lights + 3 * block.light, "ambient": 6 * num_lights}[block.kind]
    return at + np.arange(3)


@dataclass(frozen=True)
class Layout:
    """The free parameters as data for one program per model, options, light count and size class
    (whichever are free): the lighting is `base + tie @ z`, `z` of `_full`'s size, one slot a free
    component (a white intensity's value in its first slot, tied to its three channels; the other
    slots and those of known components have zero columns and never move). `live`: the slots that are
    parameters, in the order of `names`."""

    base: np.ndarray
    tie: np.ndarray
    live: np.ndarray
    names: tuple[str, ...]

    @classmethod
    def of(cls, blocks: tuple[Block, ...], scene: dp.Scene) -> "Layout":
        full, num = _full(scene), int(scene.lights.position.shape[0])
        tie, live, names = np.zeros((full.size, full.size)), [], []
        for b in blocks:
            slots = _slots(b, num)
            if b.size == 1:
                tie[slots, slots[0]] = 1
                live.append(slots[0])
            else:
                tie[slots, slots] = 1
                live.extend(slots)
            names.extend(b.names)
        base = np.where(tie.sum(axis=1) > 0, 0.0, full)
        return cls(base, tie, np.asarray(live, np.int64), tuple(names))

    def start(self, full: np.ndarray) -> np.ndarray:
        """The `z` of the lighting `full` (`_full`'s vector): each live slot its value (a white
        intensity's: its channels' mean), the other slots 0."""
        return (self.tie.T @ full) / np.maximum(self.tie.sum(axis=0), 1)


def _lighting(scene: dp.Scene, full) -> dp.Scene:
    """`scene` lit by `_full`'s vector `full`."""
    num = scene.lights.position.shape[0]
    dtype = scene.lights.position.dtype
    full = full.astype(dtype)
    lights = dp.PointLights(full[: 3 * num].reshape(num, 3), full[3 * num : 6 * num].reshape(num, 3), scene.lights.attenuation)
    return dp.Scene(scene.mesh, scene.camera, lights, full[6 * num :])


def _theta_of(model, z):
    """The material at solver coordinates `z`: the linear coefficients as they are (no bound: a
    softplus at 0 is flat, and a coefficient that passes near 0 on the way would stay there), h = 1 + softplus."""
    return jnp.concatenate([z[: model.num_linear], 1 + softplus(z[model.num_linear :])]) if model.has_h else z


def _alone(scene: dp.Scene, full, i: int) -> dp.Scene:
    """Light i of the lighting `full` alone, at unit intensity, with no ambient."""
    dtype = scene.lights.position.dtype
    lights = dp.PointLights(full[3 * i : 3 * i + 3].astype(dtype)[None], jnp.ones((1, 3), dtype),
                            scene.lights.attenuation[i : i + 1])
    return dp.Scene(scene.mesh, scene.camera, lights, jnp.zeros(3, dtype))


def _frames(options, data) -> tuple:
    """What the rows' terms need of the views alone, no light: computed once per solve, where each
    step would otherwise fragment and interpolate every row again for each light and direction.

    `data` is `_terms_at`'s `(scenes, sizes, face, local, view_of, tiles, visible)`. Returns `((valid,
    per_view), per_scene)`: `valid` `(P,)` the rows that are not padding; per view, at its rows
    (elsewhere at its first row's), `(mine, face, bary, frame, seen)`: with Phong shading `frame`
    is `point_frame`'s position, normal and view direction and `seen` the visibility `(M, P)` (or
    `None` without shadows); otherwise both are `None` and `per_scene` holds the view's per-vertex or
    per-face visibility. Everything in `(valid, per_view)` has its rows on the last axis (`_tile_of`).
    """
    scenes, sizes, face, local, view_of, _, visible = data
    screen = options.interpolation == "screen"
    per_view, per_scene = [], []
    for v, scene in enumerate(scenes):
        mine = view_of == v
        first = jnp.argmax(mine)
        f, p = jnp.where(mine, face, face[first]), jnp.where(mine, local, local[first])
        bary, lam, _ = pixel_fragments(scene, f, p, sizes[v])
        b = lam if screen else bary
        if options.shading != "phong":
            per_view.append((mine, f, b, None, None))
            per_scene.append(visible[v])
            continue
        facing = front_facing(scene) if options.two_sided else None
        seen = None if visible[v] is None else jnp.take(visible[v], p, axis=1).astype(b.dtype)
        per_view.append((mine, f, b, point_frame(scene, f, b, options, facing), seen))
        per_scene.append(None)
    return (view_of >= 0, tuple(per_view)), tuple(per_scene)


def _tile_of(frames, start, tile: int):
    """`frames` (`_frames`) at the rows `start .. start + tile` only."""
    rows, per_scene = frames
    return jax.tree.map(lambda x: rows_slice(x, start, tile, -1), rows), per_scene


def _light_terms(options, data, frames, full, i: int, dtype):
    """Light i's terms at unit intensity in every view's rows (`frames`): its diffuse `(1, P)`, and its
    specular coefficients `(J, 1, P)` and bases `(J, P)`; one channel, since a white unit light's terms
    are the same in all three. Phong shading lights `point_frame`'s points (`point_terms`); Gouraud
    and flat shading take the scene's per-vertex or per-face geometry with the light alone, at the
    rows' faces and weights (`pixel_terms`); the visibility is the light's own row of `frames`'."""
    scenes = data[0]
    (valid, per_view), per_scene = frames
    out = None
    for scene, (mine, f, b, frame, seen), visible in zip(scenes, per_view, per_scene):
        alone = _alone(scene, full, i)
        if frame is not None:
            n_dot_l, base, weight = point_terms(*frame, alone.lights, options.specular,
                                                None if seen is None else seen[i : i + 1])
            terms = (weight * jnp.maximum(n_dot_l, 0), weight[:, None], base)
        else:
            mine_vis = None if visible is None else jax.tree.map(lambda a: a[i : i + 1], visible)
            t = pixel_terms(scene_geometry(alone, options, mine_vis), alone, f, b, options)
            terms = (t.diffuse[:1], t.coef[:, :1], t.base)
        out = terms if out is None else tuple(jnp.where(mine, x, y) for x, y in zip(terms, out))
    return tuple(jnp.where(valid, x, 0).astype(dtype) for x in out)


def _basis(model, options, data, frames, theta, full):
    """The model image `(3, P)` at physical material `theta` and lighting `full` (`_full`'s vector),
    `I = Ia ra A + sum_i I_i (rd D_i + rs S_i(h))` (`D_i`, `S_i` light i's terms at unit intensity,
    `A` 1 on the rows that count), and the images `(1, P)` its derivative is a sum of: `A`, then per
    light `D_i`, `S_i`, `dS_i/dh` and the derivatives of `D_i` (then `S_i`) along each axis of its
    position (`S_i`'s are left out without h). Each light's terms and their 3 position derivatives
    come from one forward-mode pass over its rows (`frames`: `_frames`)."""
    dtype = theta.dtype
    num = data[0][0].lights.position.shape[0]
    c = model.coefficients(theta[: model.num_linear])
    h = theta[-1] if model.has_h else None
    valid = frames[0][0].astype(dtype)[None]
    image = valid * (full[6 * num :] * c[0])[:, None]
    basis = [valid]
    for i in range(num):

        def light(p, i=i):
            d, coef, base = _light_terms(options, data, frames, full.at[3 * i : 3 * i + 3].set(p), i, dtype)
            return (d, *specular_sum_and_derivative(coef, base, h)) if model.has_h else (d,)

        position = full[3 * i : 3 * i + 3]
        terms, moved = jax.vmap(lambda t: jax.jvp(light, (position,), (t,)), out_axes=(None, 0))(jnp.eye(3, dtype=dtype))
        intensity = full[3 * num + 3 * i : 3 * num + 3 * i + 3]
        lit = c[1][:, None] * terms[0] + (c[2][:, None] * terms[1] if model.has_h else 0)
        image = image + intensity[:, None] * lit
        basis += [*terms, *moved[0]] + ([*moved[1]] if model.has_h else [])
    return image, basis


def _coefficients(model, theta, full, dtheta, dfull):
    """The weights `(K, 3)` of `_basis`'s images in the image's derivative along `(dtheta, dfull)`
    (linear in them): the image is linear in ra, rd, rs, each intensity and the ambient."""
    num = (full.size - 3) // 6
    n = model.num_linear
    c, dc = model.coefficients(theta[:n]), model.coefficients(dtheta[:n])
    dh = dtheta[-1] if model.has_h else 0.0
    ambient = full[6 * num :]
    out = [dfull[6 * num :] * c[0] + ambient * dc[0]]
    for i in range(num):
        intensity, di = full[3 * num + 3 * i : 3 * num + 3 * i + 3], dfull[3 * num + 3 * i : 3 * num + 3 * i + 3]
        dp = dfull[3 * i : 3 * i + 3]
        out.append(di * c[1] + intensity * dc[1])
        if model.has_h:
            out += [di * c[2] + intensity * dc[2], intensity * c[2] * dh]
        out += [intensity * c[1] * dp[a] for a in range(3)]
        if model.has_h:
            out += [intensity * c[2] * dp[a] for a in range(3)]
    return jnp.stack(out)


@partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _joint_image(model, options, data, frames, theta, full):
    """`_basis`'s model image `(3, P)`; equal to `_image` of the scene's `_terms_at`. Its derivative is
    `_coefficients`' sum of `_basis`'s images (none along `data` and `frames`)."""
    return _basis(model, options, data, frames, theta, full)[0]


@_joint_image.defjvp
def _joint_image_jvp(model, options, primals, tangents):
    data, frames, theta, full = primals
    _, _, dtheta, dfull = tangents
    image, basis = _basis(model, options, data, frames, theta, full)
    weights = _coefficients(model, theta, full, dtheta, dfull)
    return image, sum(w[:, None] * b for w, b in zip(weights, basis))


def _image_rows(model, options, data, frames, theta, full):
    """The model image `(P, 3)` at physical material `theta` and lighting `full` (`_full`'s vector);
    `frames`: `_frames(options, data)`."""
    return _joint_image(model, options, data, frames, theta, full).T


def _residual(model, options, y, args):
    """The weighted data residuals (flat) and the prior rows at solver coordinates `y`."""
    data, frames, target, sqrt_w, (base, tie), (mean, weight) = args
    k = model.num_params
    z = y[k:]
    r = sqrt_w * (_image_rows(model, options, data, frames, _theta_of(model, y[:k]), base + tie @ z) - target)
    return jnp.concatenate([r.reshape(-1), (z - mean) * weight])


def _data_normal(model, options, data, frames, target, sqrt_w, layout, theta, z):
    """The weighted data residuals `(3, P)`, the image `(3, P)`, and `J^T J`, `J^T r` of the residuals
    in `(theta, z)` (physical material, lighting slots): per channel, the products of `_basis`'s
    weighted images (one pass over the pixels; once for all three channels where the weights
    `sqrt_w` are one column, the same in every channel), mapped to the parameters by
    `_coefficients`' Jacobian (a few numbers)."""
    base, tie = layout
    full = base + tie @ z
    # Phong shading's rows tile by tile, over the tiles that hold rows only (a size class's capacity may
    # be up to 4 times its rows); Gouraud and flat shading's in one pass, as a tile would compute the
    # mesh's per-vertex or per-face geometry again.
    tiles, capacity = data[5] if options.shading == "phong" else None, target.shape[0]
    tile = capacity if tiles is None else tile_rows(capacity)

    def piece(start):  # the rows of one tile: its images and their products
        image, basis = _basis(model, options, data, _tile_of(frames, start, tile), theta, full)
        w = rows_slice(sqrt_w, start, tile, 0).T
        r = w * (image - rows_slice(target, start, tile, 0).T)
        return (r, image), products([b * w for b in basis], r), ()  # (3 or 1, K, K), (3, K)

    (r, image), (gram, grad), _ = over_tiles(piece, 1 if tiles is None else tiles, tile, capacity)
    r, image = untile(r), untile(image)
    gram = jnp.broadcast_to(gram, (3, *gram.shape[1:]))
    k = theta.size
    t = jax.jacfwd(lambda dx: _coefficients(model, theta, full, dx[:k], tie @ dx[k:]))(jnp.zeros(k + z.size, theta.dtype))
    return r, image, jnp.einsum("kcy,ckl,lcz->yz", t, gram, t), jnp.einsum("kcy,ck->y", t, grad)


def _normal(model, options):
    """`normal(y, args)` for `fitting._closed_form.ClosedFormLM`: the residual and `J^T J`, `J^T r`
    in closed form (`_data_normal`) with the priors' rows, in the solver's coordinates; its `aux`
    is the image rows `(P, 3)` and the data's `J^T J` in the physical parameters (what the result
    reports), so the answer needs no pass of its own."""

    def normal(y, args):
        data, frames, target, sqrt_w, layout, (mean, weight) = args
        k = model.num_params
        u, z = y[:k], y[k:]
        theta, slope = jax.jvp(partial(_theta_of, model), (u,), (jnp.ones_like(u),))  # element-wise: its slopes
        r, image, jtj, jtr = _data_normal(model, options, data, frames, target, sqrt_w, layout, theta, z)
        chain = jnp.concatenate([slope, jnp.ones_like(z)])
        prior = (z - mean) * weight
        gram = (jtj * jnp.outer(chain, chain)).at[k:, k:].add(jnp.diag(weight * weight))
        grad = (jtr * chain).at[k:].add(weight * prior)
        return jnp.concatenate([r.T.reshape(-1), prior]), gram, grad, (image.T, jtj)

    return normal


@jit(static_argnames=("model_name", "options", "max_steps"))
def _solve(data, target, sqrt_w, layout, prior, z0, rtol, atol, *, model_name, options, max_steps):
    """LM over (the material's solver coordinates, the lighting's `z`); `layout` = (base, tie), `prior` =
    (mean, weight) per `z` slot (weight 0: none). Returns the physical material, `z`, success, steps,
    and the image rows and the data's `J^T J` there (`_normal`'s aux)."""
    import optimistix as optx

    from ._closed_form import ClosedFormLM

    model = get_model(model_name)
    k = model.num_params
    args = (data, _frames(options, data), target, sqrt_w, layout, prior)
    solver = ClosedFormLM(rtol=rtol, atol=atol, normal=_normal(model, options))
    sol = optx.least_squares(partial(_residual, model, options), solver, z0, args, max_steps=max_steps, throw=False)
    y = sol.value
    return (_theta_of(model, y[:k]), y[k:], sol.result == optx.RESULTS.successful, sol.stats["num_steps"],
            sol.state.aux)


def _outlying(r):
    """Cauchy weights `(P, 1)` (square roots) of the weighted residual rows `r` `(P, 3)`: 1 for a residual well
    inside 2.4 robust standard deviations of the rows' (1.4826 times the median absolute one, over the
    rows that count), falling as its inverse beyond."""
    size = jnp.max(jnp.abs(r), axis=-1, keepdims=True)
    counted = np.asarray(size[:, 0]) > 0
    scale = 2.385 * 1.4826 * float(np.median(np.asarray(size)[counted])) if counted.any() else 1.0
    return 1 / jnp.sqrt(1 + (size / max(scale, np.finfo(np.float64).tiny)) ** 2)


def _coordinates(model, theta, z, dtype) -> np.ndarray:
    """The solver coordinates (`_theta_of`) of physical `theta`, then `z`; h moved off 1 (softplus is flat there)."""
    y = np.asarray(theta, np.float64).copy()
    if model.has_h:
        y[-1] = float(softplus_inverse(max(y[-1] - 1.0, 0.05)))
    return np.concatenate([y, np.asarray(z, np.float64)]).astype(dtype)


def _shared_lighting(scenes) -> None:
    first = scenes[0]
    for i, s in enumerate(scenes[1:], 1):
        same = (s.lights.position.shape == first.lights.position.shape
                and all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in
                        ((s.lights.position, first.lights.position), (s.lights.intensity, first.lights.intensity),
                         (s.lights.attenuation, first.lights.attenuation), (s.ambient, first.ambient))))
        if not same:
            raise FitError(f"free lights: scene {i} is lit differently from scene 0; the free parameters are one"
                           " lighting's, shared by every view")


def _ambiguities(blocks, priors, num_lights: int) -> tuple[tuple[Block, str, tuple[str, ...]], ...]:
    """Each scale no image determines: `(the block held at its scene value, what it scales, the products
    that are identified)`."""
    out = []
    intensities = [b for b in blocks if b.kind == "intensity"]
    if len(intensities) == num_lights and not any(b.name in priors for b in intensities):
        held = intensities[0]
        others = tuple(f"{b.name} / {held.name}" for b in intensities[1:])
        out.append((held, "rd, rs and every light's intensity", (f"rd * {held.name}", f"rs * {held.name}") + others))
    ambient = [b for b in blocks if b.kind == "ambient"]
    if ambient and ambient[0].name not in priors:
        out.append((ambient[0], "ra and the ambient", ("ra * ambient",)))
    return tuple(out)


def _rows_of(problem):
    """The rasterizations and row layout of a built problem, as `_terms_at` takes them (less `visible`)."""
    rasters = [_rasterized(v.scene) for v in problem.views]
    local, view_of = _row_layout(problem.views, problem.rows)
    face = np.empty_like(local)
    for v, r in enumerate(rasters):
        mine = view_of == v
        face[mine] = r.face_id.reshape(-1)[local[mine]]
    face[view_of < 0] = rasters[0].face_id.reshape(-1)[local[0]]
    return rasters, (tuple(r.scene for r in rasters), np.stack([r.size for r in rasters]), face, local, view_of,
                     problem.terms.tiles)


def _flipped(moved, visible, rows, shading: str, faces) -> np.ndarray:
    """`(P,)` bool: the rows whose visibility (any light) differs between `moved` and `visible` (per view,
    `visibility_at`'s): Phong shading's at the row's pixel, Gouraud's at any corner of its face (front
    or back), flat shading's at its face; `faces` `(F, 3)` per view."""
    _, _, face, local, view_of, _ = rows
    out = np.zeros(view_of.shape, bool)
    for v, (m, w) in enumerate(zip(moved, visible)):
        mine = np.flatnonzero(view_of == v)
        if shading == "phong":
            changed = np.any(np.asarray(m) != np.asarray(w), axis=0)[local[mine]]
        elif shading == "flat":
            changed = np.any(np.asarray(m) != np.asarray(w), axis=0)[face[mine]]
        else:
            corner = np.zeros(np.asarray(m[0]).shape[1], bool)
            for a, b in zip(m, w):
                if a is not None:
                    corner |= np.any(np.asarray(a) != np.asarray(b), axis=0)
            changed = np.any(corner[np.asarray(faces[v])[face[mine]]], axis=1)
        out[mine] = changed
    return out


def _without(problem, rows: np.ndarray):
    """`problem` with the rows `rows` (`(P,)` bool, stacked) left out: their weights 0, counted as
    edges of their views."""
    views, start = [], 0
    for v in problem.views:
        n = v.pixels.size
        out = rows[start : start + n]
        views.append(replace(v, weight=np.where(out[:, None], 0.0, v.weight), edges=v.edges + int(out.sum())))
        start += n
    keep = jnp.asarray(~rows[:, None], problem.weight.dtype)
    dropped = int(np.sum(np.asarray(problem.weight)[rows] > 0))
    return replace(problem, views=tuple(views), weight=problem.weight * keep, num_residuals=problem.num_residuals - dropped,
                   unit_weight=False)


def fit_free(targets, scenes, *, free, priors, model: str, shading, specular, geometry: dict, options: dict,
             start: FitResult) -> FitResult:
    """The joint fit of the material and the free scene parameters (module docstring), from `start`:
    the fit of `model` with the scene's lights (its material is the start, its noise the priors' unit)."""
    t0 = time.perf_counter()
    scenes = list(scenes) if isinstance(scenes, (list, tuple)) else [scenes]
    _shared_lighting(scenes)
    scene = scenes[0]
    blocks = blocks_of(free, scene)
    prior = priors_of(priors, blocks, scene)
    ambiguous = _ambiguities(blocks, prior, int(scene.lights.position.shape[0]))
    held = {a[0] for a in ambiguous}
    layout = Layout.of(tuple(b for b in blocks if b not in held), scene)
    mdl = get_model(model)
    render = dp.RenderOptions(shading, specular, geometry["interpolation"], geometry["two_sided"], geometry["shadows"])
    problem = build_problem(targets, scenes, shading=shading, specular=specular, **geometry)
    dtype = problem.target.dtype
    rasters, rows = _rows_of(problem)
    # The priors' rows in the units of the data's: (p - value) / sigma times the target's noise (floored
    # at PRIOR_FLOOR of the peak: on a noise-free target a prior still pins what the data leave flat).
    noise = max(start.noise_sigma if np.isfinite(start.noise_sigma) else 0.0, PRIOR_FLOOR * problem.peak) / problem.scale
    full = _full(scene)
    z, inv_sigma = layout.start(full), np.zeros(full.size)
    mean = z.copy()  # a prior's value, else the scene's (and no weight)
    for b in blocks:
        if b.name in prior and b not in held:
            slots = _slots(b, int(scene.lights.position.shape[0]))[: b.size]
            mean[slots], inv_sigma[slots] = prior[b.name][0], 1 / prior[b.name][1]
    if start.material is None:
        raise FitError(f"free lights: the fit with the scene's lights gave no material to start from ({start.message})")
    theta0 = mdl.theta_from_material(start.material)
    theta0[: mdl.num_linear] /= problem.scale
    from ._fit import solve_rtol

    rtol = solve_rtol("lm", options.get("rtol"), dtype)
    atol = options.get("atol") or 100 * float(jnp.finfo(dtype).eps) * problem.weighted_peak
    # One column where every channel of a row weighs the same (always, but for per-channel weights or
    # non-finite values): the Gram matrix of the derivative images is then formed once for the three.
    w = np.asarray(problem.weight)
    same = problem.unit_weight or np.array_equal(w, np.broadcast_to(w[:, :1], w.shape))
    sqrt_w = jnp.sqrt(problem.weight[:, :1] if same else problem.weight)
    tied = (layout.base.astype(dtype), layout.tie.astype(dtype))
    visible = tuple(visibility_at(r, render, r.scene) for r in rasters)
    faces, edge_rows = [r.scene.mesh.faces for r in rasters], 0
    counted = np.asarray(jnp.any(problem.weight > 0, axis=-1))
    statics = dict(model_name=mdl.name, options=render)
    setup = time.perf_counter() - t0
    run_seconds, compile_seconds, steps, converged, rounds, theta, settled = 0.0, 0.0, 0, False, 0, theta0, True
    weight, robust = sqrt_w, False  # robust: this solve's weights are `_outlying`'s
    for rounds in range(1, SHADOW_ROUNDS + 2):  # and a last solve weighing every row as given
        t1, weighted = time.perf_counter(), robust
        theta, z, ok, n, (image, jtj) = jax.tree.map(np.asarray, _solve(
            (*rows, visible), problem.target, weight, tied, (mean.astype(dtype), (inv_sigma * noise).astype(dtype)),
            _coordinates(mdl, theta, z, dtype), dtype.type(rtol), dtype.type(atol),
            max_steps=options.get("max_steps", 256), **statics))
        t2 = time.perf_counter()
        compiling = dp.compile_wall_seconds(t1, t2)
        run_seconds, compile_seconds = run_seconds + t2 - t1 - compiling, compile_seconds + compiling
        steps, converged = steps + int(n), bool(ok)
        if not render.shadows:
            break
        lit = layout.base + layout.tie @ z
        moved = tuple(visibility_at(r, render, _lighting(r.scene, jnp.asarray(lit))) for r in rasters)
        flipped = _flipped(moved, visible, rows, shading, faces) & counted
        settled = not flipped.any()
        if (settled and not robust) or rounds > SHADOW_ROUNDS:
            break
        if settled:  # after a robust solve: a last one weighs every row as given
            weight, robust = sqrt_w, False
        else:
            if flipped.sum() <= EDGE_FLIPS * counted.sum():
                # The shadows have all but settled: the few rows whose visibility the last solve
                # changed lie on a shadow's edge, and there, weighed down, they can still pull each
                # solve a hair off, so that they flip back and forth and the shadows never settle.
                # They are left out, as the rows beside a shadow's edge are.
                problem, counted, edge_rows = _without(problem, flipped), counted & ~flipped, edge_rows + int(flipped.sum())
                sqrt_w = sqrt_w * jnp.asarray(~flipped[:, None], sqrt_w.dtype)
            # Where the shadows moved, the pixels they moved over, and those they will, had the wrong
            # visibility in this solve, and their residuals (the size of a light's whole term) held the
            # lights back. The next solve weighs each row down by its residual here (Cauchy weights).
            weight, robust = sqrt_w * _outlying(sqrt_w * (image - problem.target)), True
        visible = moved
    labels = dict(shading=shading, specular=specular, **{k: geometry[k] for k in ("interpolation", "two_sided", "shadows")})
    labels["shadows_settled"] = settled and not weighted  # the answer is a solve with the given weights
    labels["shadow_edge_rows"] = edge_rows  # left out as they flipped when the shadows all but settled
    times = dict(setup_seconds=setup + start.setup_seconds, compile_seconds=compile_seconds, run_seconds=run_seconds)
    return _result(problem, mdl, layout, blocks, ambiguous, prior, theta, z, image, jtj, inv_sigma, converged, steps,
                   rounds, start, options, times, labels)


def _result(problem, mdl, layout, blocks, ambiguous, prior, theta, z, image, jtj, inv_sigma, converged, steps, rounds,
            start, options, times, labels) -> FitResult:
    """The `FitResult` of a joint solve: the live parameters' values, standard errors from the
    information `J^T J / s^2 + diag(1 / sigma^2)`, identifiability, the verdict and the fitted scene."""
    scale = problem.scale
    k = mdl.num_params
    n_rows = sum(v.pixels.size for v in problem.views)
    fitted = image[:n_rows].astype(np.float64) * scale
    r = np.sqrt(np.asarray(problem.weight, np.float64)) * (image.astype(np.float64) - np.asarray(problem.target, np.float64))
    rss, m = float(np.sum(r * r)), problem.num_residuals
    cols = np.r_[np.arange(k), k + layout.live]
    names = list(mdl.names) + list(layout.names)
    n = len(names)
    values = np.r_[np.asarray(theta, np.float64), np.asarray(z, np.float64)[layout.live]]
    finite = bool(np.all(np.isfinite(values)) and np.all(np.isfinite(jtj)))
    s2 = max(rss / max(m - n, 1), np.finfo(np.float64).tiny)
    data = np.asarray(jtj, np.float64)[np.ix_(cols, cols)] / s2 if finite else np.full((n, n), np.nan)
    pinned = np.r_[np.zeros(k, bool), inv_sigma[layout.live] > 0]  # a prior's
    info = data + np.diag(np.r_[np.zeros(k), inv_sigma[layout.live] ** 2])
    reasons = {}
    for held, what, known in ambiguous:
        scaled = [x for x in names if x.startswith(("rd", "rs")) or ".intensity" in x] if held.kind == "intensity" \
            else [x for x in names if x.startswith("ra")]
        for x in scaled:
            reasons[x] = (f"known only up to a common scale of {what}: the fit held {held.name} at its scene value;"
                          f" identified: {', '.join(known)}")
    cov, cond = np.full((n, n), np.nan), float("inf")
    keep = [i for i, x in enumerate(names) if x not in reasons]
    if finite and keep:
        # Directions the data leave (numerically) flat: not identified unless a parameter along one
        # has a prior, which then decides it.
        sub = data[np.ix_(keep, keep)]
        d = np.sqrt(np.maximum(np.diag(sub), 0))
        seen = [j for j in range(len(keep)) if d[j] > 0]
        for j in np.flatnonzero(d == 0):
            if not pinned[keep[j]]:
                reasons.setdefault(names[keep[j]], "no counted pixel depends on it")
        if seen:
            w, v = np.linalg.eigh(sub[np.ix_(seen, seen)] / np.outer(d[seen], d[seen]))
            cond = float(np.sqrt(w[-1] / w[0])) if w[0] > 0 else float("inf")
            tiny = _NULL * w[-1] * float(np.finfo(problem.target.dtype).eps / np.finfo(np.float64).eps)
            for col in np.flatnonzero(w < tiny):
                along = [keep[seen[j]] for j in np.flatnonzero(np.abs(v[:, col]) > 0.2)]
                if not any(pinned[i] for i in along):
                    for i in along:
                        reasons.setdefault(names[i], "not determined by the data: a combination with it leaves the"
                                                     " image (numerically) unchanged; fix it or give it a prior")
        good = [i for i in keep if names[i] not in reasons]
        if good:
            c = np.linalg.inv(info[np.ix_(good, good)])
            if np.all(np.isfinite(c)) and np.all(np.diag(c) > 0):
                cov[np.ix_(good, good)] = c
    unit = np.r_[np.full(mdl.num_linear, scale), np.ones(n - mdl.num_linear)]
    se = np.sqrt(np.maximum(np.diag(cov), 0))
    se = np.where(np.isfinite(se), se, np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    np.fill_diagonal(corr, 1.0)
    values, se = values * unit, se * unit
    stats = _goodness(fitted, problem, eps=problem.resolution(0.0), robust=False,
                      tolerance=options.get("tolerance", start.tolerance)) if finite else {}
    cfg = dict(model=mdl.name, solver="optimistix-lm", loss="l2", **labels, free=tuple(b.name for b in blocks),
               priors={x: (p[0].tolist(), p[1].tolist()) for x, p in prior.items()}, shadow_rounds=rounds)
    if ambiguous:
        cfg["identified"] = tuple(p for _, _, known in ambiguous for p in known)
    success, message = converged and finite, "" if converged else "the solve did not converge"
    if success and not labels["shadows_settled"]:
        success, message = False, (f"the cast shadows did not settle in {rounds} solves (each holds the shadows of"
                                   " its start's lights): start nearer, or mask the shadows")
    negative = [f"{x} = {v:.3g}" for x, v, e in zip(names, values, se)
                if (x.startswith(("ra", "rd", "rs")) or ".intensity" in x or x.startswith("ambient")) and v < -3 * e]
    if success and negative:
        success, message = False, f"negative beyond 3 standard errors: {', '.join(negative)}"
    warnings: tuple = ()
    if stats.get("explained") is False:
        warnings = (misfit_message(stats, mdl.name, cfg),)
        if success:
            success, message = False, warnings[0]
    if ambiguous and success:
        success = False
        message = "; ".join(f"{what} are known only up to a common scale (the fit held {held.name} at its scene"
                            f" value): leave one of them out of free, or give it a prior" for held, what, _ in ambiguous)
    s0 = problem.views[0].scene
    fitted_scene = _lighting(s0, jnp.asarray(layout.base + layout.tie @ np.asarray(z, np.float64))) if finite else None
    return FitResult(
        material=mdl.material(np.maximum(values[:k], 0)) if finite else None,
        params={x: float(v) for x, v in zip(names, values)},
        stderr={x: float(v) for x, v in zip(names, se)},
        success=success,
        message=message,
        num_steps=steps,
        loss=float(0.5 * rss * scale**2),
        rmse=float(np.sqrt(rss / max(m, 1)) * scale),
        num_residuals=m,
        correlation=corr,
        condition_number=cond,
        identifiable={x: x not in reasons for x in names},
        reasons=reasons,
        masked_saturated=sum(v.saturated for v in problem.views),
        masked_nonfinite=sum(v.nonfinite for v in problem.views),
        masked_edges=sum(v.edges for v in problem.views),
        model=mdl.name,
        solver="optimistix-lm",
        options=cfg,
        **times,
        warnings=warnings,
        scene=fitted_scene,
        **stats,
        _views=tuple(replace(v, scene=None) for v in problem.views),
        _fitted=fitted,
    )
