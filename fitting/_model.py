"""Material models: which parameters are free, how they map to (ra, rd, rs, h), and the image they predict.

Physical parameters are a flat vector `theta = (x, h)`: `x` holds the model's free linear
coefficients, tied to the per-channel `(ra_r, ra_g, ra_b, rd_r, ..., rs_b)` by a 0/1 matrix
`T` of shape `(9, n)`; `h` is present unless the model is diffuse.

The solvers work in unconstrained coordinates `y`: `x = softplus(y_x)` and
`h = 1 + softplus(y_h)`, which keeps `ra, rd, rs >= 0` and `h >= 1` and is smooth; the
inverse `softplus^-1(z) = z + log(-expm1(-z))` is exact and finite for large `z` (h = 1000).
"""

from dataclasses import dataclass
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
from diffphong import lighting

from ._terms import Terms

MODELS = ("gray", "rgb", "diffuse", "rgb-white-specular", "rgb-diffuse")
_CHANNELS = ("r", "g", "b")


@dataclass(frozen=True)
class Model:
    """A material model: its name, parameter names and the tie matrix `T` (9, n)."""

    name: str
    linear_names: tuple[str, ...]
    tie: tuple[tuple[int, ...], ...]  # for each of the 9 per-channel coefficients, its free index or -1
    has_h: bool

    @property
    def names(self) -> tuple[str, ...]:
        return self.linear_names + (("h",) if self.has_h else ())

    @property
    def num_linear(self) -> int:
        return len(self.linear_names)

    @property
    def num_params(self) -> int:
        return len(self.names)

    def tie_matrix(self, dtype) -> np.ndarray:
        t = np.zeros((9, self.num_linear), dtype)
        for row, col in enumerate(self.tie):
            if col >= 0:
                t[row, col] = 1
        return t

    def coefficients(self, x: jax.Array) -> jax.Array:
        """Free linear coefficients `(n,)` -> per-channel `(3, 3)`: rows ra, rd, rs; columns RGB."""
        return (jnp.asarray(self.tie_matrix(np.float64), x.dtype) @ x).reshape(3, 3)

    def material(self, theta: np.ndarray) -> dp.Material:
        theta = np.asarray(theta, np.float64)
        c = (self.tie_matrix(np.float64) @ theta[: self.num_linear]).reshape(3, 3)  # as `coefficients`, on the host
        h = theta[-1] if self.has_h else 1.0
        return dp.Material(ra=_squeeze(c[0]), rd=_squeeze(c[1]), rs=_squeeze(c[2]), h=max(float(h), 1.0))

    def theta_from_material(self, material: dp.Material) -> np.ndarray:
        """The physical vector of a material (channels averaged where the model ties them)."""
        c = np.concatenate([np.asarray(material.ra), np.asarray(material.rd), np.asarray(material.rs)]).astype(np.float64)
        t = self.tie_matrix(np.float64)
        x = (t.T @ c) / np.maximum(t.sum(axis=0), 1)
        return np.concatenate([x, [float(material.h)]]) if self.has_h else x


def _squeeze(c: np.ndarray):
    return float(c[0]) if np.all(c == c[0]) else c


def _channel_tie(ra: str, rd: str, rs: str) -> tuple[tuple[str, ...], tuple[int, ...]]:
    names: list[str] = []
    tie = []
    for kind, mode in (("ra", ra), ("rd", rd), ("rs", rs)):
        if mode == "gray":
            names.append(kind)
            tie += [len(names) - 1] * 3
        elif mode == "rgb":
            for c in _CHANNELS:
                names.append(f"{kind}_{c}")
                tie.append(len(names) - 1)
        else:
            tie += [-1] * 3
    return tuple(names), tuple(tie)


def get_model(name: str) -> Model:
    dp.check_option("model", name, MODELS)
    modes = {
        "gray": ("gray", "gray", "gray"),
        "rgb": ("rgb", "rgb", "rgb"),
        "diffuse": ("gray", "gray", "none"),
        "rgb-white-specular": ("rgb", "rgb", "gray"),
        "rgb-diffuse": ("rgb", "rgb", "none"),  # matte and coloured: RGB ra, rd; no rs, no h
    }[name]
    names, tie = _channel_tie(*modes)
    return Model(name=name, linear_names=names, tie=tie, has_h=modes[2] != "none")


# The carrier of each family of models: a model's solve runs in its family's program, with the
# model's ties as data (`Tied`), so one program serves every model of a family.
FAMILIES = {True: "rgb", False: "rgb-diffuse"}  # has_h -> the carrier, whose slots hold every model's parameters


def family(model: Model) -> Model:
    """The carrier model of `model`'s family: `rgb` for models with h, `rgb-diffuse` for matte ones."""
    return get_model(FAMILIES[model.has_h])


def family_slots(model: Model) -> np.ndarray:
    """Where each of `model`'s parameters sits among its family's: `(num_params,)` int.

    A free coefficient takes the slot of the first per-channel coefficient it is tied to (gray
    ra: ra_r's; rgb-white-specular's rs: rs_r's), h the carrier's last; the other slots are
    unused (their tie columns zero)."""
    carrier = family(model)
    first = {row: col for row, col in enumerate(carrier.tie) if col >= 0}  # per-channel row -> carrier slot
    linear = [first[model.tie.index(i)] for i in range(model.num_linear)]
    return np.asarray(linear + ([carrier.num_params - 1] if model.has_h else []), np.int64)


def family_tie(model: Model, dtype) -> np.ndarray:
    """`model`'s ties in its family's slots: `(9, carrier.num_linear)`, zero columns at unused slots."""
    carrier = family(model)
    out = np.zeros((9, carrier.num_linear), dtype)
    out[:, family_slots(model)[: model.num_linear]] = model.tie_matrix(dtype)
    return out


class Tied(eqx.Module):
    """A model inside its family's program: the carrier's slots, tied as the model ties them (data).

    Stands for a `Model` wherever the solve reads one: `coefficients`, `num_linear` (the
    carrier's), `has_h`, `names`. `tie` `(9, K)` is `family_tie`'s; a slot whose column is
    zero is unused (`active` False): it has no effect on the image, and the solve holds it.
    """

    tie: jax.Array
    carrier: Model = eqx.field(static=True)

    @property
    def name(self) -> str:
        return self.carrier.name

    @property
    def names(self) -> tuple[str, ...]:
        return self.carrier.names

    @property
    def num_linear(self) -> int:
        return self.carrier.num_linear

    @property
    def num_params(self) -> int:
        return self.carrier.num_params

    @property
    def has_h(self) -> bool:
        return self.carrier.has_h

    @property
    def active(self) -> jax.Array:
        """`(num_params,)` bool: the slots the model uses (h always, where the family has it)."""
        used = jnp.any(self.tie != 0, axis=0)
        return jnp.append(used, True) if self.has_h else used

    def coefficients(self, x: jax.Array) -> jax.Array:
        return (self.tie.astype(x.dtype) @ x).reshape(3, 3)


def specular_sum(terms: Terms, h) -> jax.Array:
    """`S(h)`: `(3, P)`."""
    return lighting.specular_sum(terms.coef, terms.base, h)


def _image(model: Model, terms: Terms, c, spec) -> jax.Array:
    """`A ra + D rd + S rs` `(3, P)` for per-channel coefficients `c` `(3, 3)` (rows ra, rd, rs)."""
    return lighting.combine(terms.ambient, terms.diffuse, spec if model.has_h else None, c[0], c[1], c[2])


@partial(jax.custom_jvp, nondiff_argnums=(0,))
def model_image(model: Model, terms: Terms, theta: jax.Array) -> jax.Array:
    """The model image `(3, P)` (channels first, as `terms`) at physical parameters `theta`.

    Its derivative is written out (the Jacobian columns are A, D, S(h) and rs dS/dh), so
    that a forward-mode Jacobian costs one pass over the pixels plus `k` cheap products,
    instead of `k` passes through the power. `terms` are data: no derivative flows to them.
    """
    c = model.coefficients(theta[: model.num_linear])
    return _image(model, terms, c, specular_sum(terms, theta[-1]) if model.has_h else None)


@model_image.defjvp
def _model_image_jvp(model: Model, primals, tangents):
    terms, theta = primals
    _, dtheta = tangents
    n = model.num_linear
    c, dc = model.coefficients(theta[:n]), model.coefficients(dtheta[:n])
    if not model.has_h:
        return _image(model, terms, c, None), _image(model, terms, dc, None)
    spec, dspec = lighting.specular_sum_and_derivative(terms.coef, terms.base, theta[-1])
    dimage = _image(model, terms, dc, spec) + dspec * (c[2] * dtheta[-1])[:, None]
    return _image(model, terms, c, spec), dimage


def predict(model: Model, terms: Terms, theta: jax.Array) -> jax.Array:
    """The model image `(P, 3)`, one RGB row per pixel, at physical parameters `theta`."""
    if isinstance(model, Tied):  # its tie is data, not a static argument of `model_image` (no custom JVP)
        c = model.coefficients(theta[: model.num_linear])
        return _image(model, terms, c, specular_sum(terms, theta[-1]) if model.has_h else None).T
    return model_image(model, terms, theta).T


def softplus(y):
    return jnp.logaddexp(y, 0.0)


def softplus_inverse(z):
    z = jnp.asarray(z)
    return z + jnp.log(-jnp.expm1(-z))


def to_physical(model: Model, y: jax.Array) -> jax.Array:
    theta = softplus(y)
    return theta.at[-1].add(1.0) if model.has_h else theta


def from_physical(model: Model, theta, floor: float = 1e-8) -> jax.Array:
    theta = jnp.asarray(theta)
    z = theta.at[-1].add(-1.0) if model.has_h else theta
    return softplus_inverse(jnp.maximum(z, floor))
