"""Small array helpers shared by the camera, the lighting and the fitter."""

import jax.numpy as jnp
from jaxtyping import Array, Float


def expand(x: Array, ndim: int) -> Array:
    """`x` with leading unit axes up to `ndim` dimensions (explicit broadcasting)."""
    return jnp.reshape(x, (1,) * (ndim - jnp.ndim(x)) + jnp.shape(x))


def normalize(v: Float[Array, "... 3"], eps: float = 1e-30) -> Float[Array, "... 3"]:
    """`v / |v|` with a value and gradient that stay finite at `v = 0`."""
    return v / jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=-1, keepdims=True), eps))
