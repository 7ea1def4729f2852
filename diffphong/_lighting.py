"""The Phong illumination model, split at the material, in structure-of-arrays layout.

    I = Ia ra + rd D + rs S(h),   D = sum_i Ii w_i max(N.L_i, 0),   S(h) = sum_i Ii w_i c_i^h

per RGB channel, with `c_i = max(R_i.E, 0)`, `R_i = 2 (N.L_i) N - L_i` (Phong) or
`c_i = max(N.H_i, 0)`, `H_i = normalize(L_i + E)` (Blinn, OpenGL's fixed-function
lighting), and `c_i = 0` wherever `N.L_i <= 0`. `w_i` is light i's weight at the point: its
falloff `1 / (kc + kl d + kq d^2)` (`falloff`; 1 with the default attenuation `(1, 0, 0)`), a
material-independent factor like the geometry.

`geometry` is the material-independent part at points; `diffuse_sum`, `specular_sum` and
`combine` bring in the light intensities and the material `(ra, rd, rs, h)`. The renderer
(`diffphong.shade`) and the fitter's terms and model image (`fitting`) both call these, so
the model is written once. Points lie along the last axis (`(3, P)` positions and
normals, `(M, P)` per-light terms), so that every operation is element-wise along a long
axis, which XLA vectorises on CPU. The short axes (`xyz`, lights, corners) are unrolled into
element-wise arithmetic rather than reduced: it is faster, and jax 0.10.2's CPU backend
miscompiles such small reductions of long float32 arrays (more than 16,384 points; cf.
jax-ml/jax#39103), where element-wise code is exact.
"""

from typing import Literal

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def safe_pow(x: Array, h: ArrayLike) -> Array:
    """`x^h` for `x >= 0`, `h >= 1`, with finite values and gradients at `x = 0` (there: 0)."""
    positive = x > 0
    return jnp.where(positive, jnp.exp(h * jnp.log(jnp.where(positive, x, 1))), 0)


def _dot(a: Array, b: Array) -> Array:
    """Dot product over the leading `xyz` axis, unrolled."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def unit(v: Float[Array, "3 *P"], eps: float = 1e-30) -> Float[Array, "3 *P"]:
    """`v / |v|` over the leading `xyz` axis, finite (value and gradient) at `v = 0`."""
    return v / jnp.sqrt(jnp.maximum(_dot(v, v), eps))[None]


def geometry(
    position: Float[Array, "3 P"],
    normal: Float[Array, "3 P"],
    view: Float[Array, "3 P"],
    light_position: Float[Array, "M 3"],
    specular: Literal["phong", "blinn"] = "phong",
) -> tuple[Float[Array, "M P"], Float[Array, "M P"]]:
    """The material-independent terms of the model at `P` points, per light.

    **Arguments:**

    - `position`, `normal` (unit), `view` (unit `E`, towards the viewer): `(3, P)`.
    - `light_position`: `(M, 3)` world-space light positions.
    - `specular`: `"phong"` (`max(R.E, 0)`) or `"blinn"` (`max(N.H, 0)`).

    **Returns:** `(n_dot_l, base)`, each `(M, P)`: `N.L_i` (unclamped; `diffuse_sum`
    clamps it) and the base of the specular power, set to 0 where `N.L_i <= 0`.
    """
    to_light = unit(light_position.T[:, :, None] - position[:, None, :])  # (3, M, P)
    n, e = normal[:, None, :], view[:, None, :]
    n_dot_l = _dot(n, to_light)
    if specular == "phong":
        # R.E = 2 (N.L)(N.E) - L.E: the mirror vector R is never formed.
        base = 2 * n_dot_l * _dot(n, e) - _dot(to_light, e)
    else:
        base = _dot(n, unit(to_light + e))
    return n_dot_l, jnp.where(n_dot_l > 0, jnp.maximum(base, 0), 0)


def falloff(
    position: Float[Array, "3 P"], light_position: Float[Array, "M 3"], attenuation: Float[Array, "M 3"]
) -> Float[Array, "M P"]:
    """Each light's distance falloff at `P` points: `1 / (kc + kl d + kq d^2)`, `d = |light - point|`.

    `attenuation` holds `(kc, kl, kq)` per light (OpenGL's constant, linear and quadratic
    attenuation); `(1, 0, 0)` gives exactly 1. Differentiable in the positions and the
    coefficients (the distance is floored at 1e-15, so a point at the light stays finite).
    """
    offset = light_position.T[:, :, None] - position[:, None, :]  # (3, M, P)
    d2 = jnp.maximum(_dot(offset, offset), 1e-30)
    kc, kl, kq = (attenuation[:, k][:, None] for k in range(3))
    return 1 / (kc + kl * jnp.sqrt(d2) + kq * d2)


def light_coefficients(intensity: Float[Array, "M 3"], weight: Float[Array, "M P"] | None) -> Float[Array, "M 3 #P"]:
    """`C_i = Ii w_i` per channel and point, `(M, 3, P)` (`(M, 3, 1)` where `weight` is `None`: all 1)."""
    coef = intensity[:, :, None]
    return coef if weight is None else coef * weight[:, None, :]


def light_sum(coef: Float[Array, "J 3 #P"], x: Float[Array, "J P"]) -> Float[Array, "3 P"]:
    """`sum_j coef_j x_j` per channel: the sum over lights (or light-corner pairs), unrolled."""
    out = coef[0] * x[0][None]
    for j in range(1, x.shape[0]):
        out = out + coef[j] * x[j][None]
    return out


def diffuse_sum(coef: Float[Array, "J 3 #P"], n_dot_l: Float[Array, "J P"]) -> Float[Array, "3 P"]:
    """`D = sum_j C_j max(N.L_j, 0)`, with `C_j` the light intensity `Ii` (times a weight)."""
    return light_sum(coef, jnp.maximum(n_dot_l, 0))


def specular_sum(coef: Float[Array, "J 3 #P"], base: Float[Array, "J P"], h: ArrayLike) -> Float[Array, "3 P"]:
    """`S(h) = sum_j C_j B_j^h` with the safe power (`B_j = 0` gives 0)."""
    return light_sum(coef, safe_pow(base, h))


def specular_sum_and_derivative(
    coef: Float[Array, "J 3 #P"], base: Float[Array, "J P"], h: ArrayLike
) -> tuple[Float[Array, "3 P"], Float[Array, "3 P"]]:
    """`S(h)` and `dS/dh = sum_j C_j B_j^h ln B_j`, sharing one logarithm and one power.

    Both sums are one contraction (a dot): its result is computed once, where XLA would fuse
    the unrolled sums of `light_sum` into each of the Jacobian columns that read them and
    redo them per column (measured: residual + Jacobian ~1.3x slower that way).
    """
    positive = base > 0
    log_base = jnp.log(jnp.where(positive, base, 1))
    power = jnp.where(positive, jnp.exp(h * log_base), 0)
    coef = jnp.broadcast_to(coef, coef.shape[:2] + base.shape[-1:])
    both = jnp.einsum("jcp,sjp->scp", coef, jnp.stack([power, power * log_base]))
    return both[0], both[1]


def combine(
    ambient: Float[Array, "3 #P"],
    diffuse: Float[Array, "3 P"],
    specular: Float[Array, "3 P"] | None,
    ra: Float[Array, "3 #P"],
    rd: Float[Array, "3 #P"],
    rs: Float[Array, "3"],
) -> Float[Array, "3 P"]:
    """`I = A ra + D rd + S rs` per channel (`specular=None`: no specular term). The coefficients are
    `(3,)`, or `(3, P)` where they vary over the points (an albedo map's `ra`, `rd`).

    Linear in `(ra, rd, rs)`, so the fitter also uses it for its Jacobian's columns.
    """
    image = ambient * _column(ra) + diffuse * _column(rd)
    return image if specular is None else image + specular * _column(rs)


def _column(x: Float[Array, "3 *P"]) -> Float[Array, "3 #P"]:
    return x[:, None] if x.ndim == 1 else x


def light_terms(
    n_dot_l: Float[Array, "M P"],
    base: Float[Array, "M P"],
    intensity: Float[Array, "M 3"],
    h: ArrayLike,
    weight: Float[Array, "M P"] | None = None,
) -> tuple[Float[Array, "3 P"], Float[Array, "3 P"]]:
    """`(D, S(h))` `(3, P)` from the terms of `geometry`, lights `Ii` `(M, 3)` and each light's weight
    `(M, P)` (`None`: 1): the light that `combine` multiplies by `rd` and `rs`."""
    coef = intensity[:, :, None]
    if weight is None:
        return diffuse_sum(coef, n_dot_l), specular_sum(coef, base, h)
    # The weight (> 0) scales each light's (M, P) terms, not its (M, 3, P) coefficients: a third of the products.
    return diffuse_sum(coef, n_dot_l * weight), light_sum(coef, safe_pow(base, h) * weight)


def radiance(
    n_dot_l: Float[Array, "M P"],
    base: Float[Array, "M P"],
    intensity: Float[Array, "M 3"],
    ambient: Float[Array, "3"],
    ra: Float[Array, "3 #P"],
    rd: Float[Array, "3 #P"],
    rs: Float[Array, "3"],
    h: ArrayLike,
    weight: Float[Array, "M P"] | None = None,
) -> Float[Array, "3 P"]:
    """The model's RGB intensity `(3, P)` from the terms of `geometry`, lights `Ii` `(M, 3)`, `Ia` `(3,)`
    and each light's weight at each point `(M, P)` (its `falloff`; `None`: 1)."""
    return combine(ambient[:, None], *light_terms(n_dot_l, base, intensity, h, weight), ra, rd, rs)
