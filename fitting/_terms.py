"""What a fit precomputes once: per-pixel terms of the image model that do not depend on the material.

For every covered pixel p and channel c the rendered image is

    I_cp = A_cp ra_c + D_cp rd_c + rs_c S_cp(h),   S_cp(h) = sum_j C_jcp B_jp^h

where A = Ia, D = sum_j C_j max(N.L_j, 0), and the `J` specular terms are one per light
for phong/flat shading (C = Ii f_i, B = max(R_i.E, 0) or max(N.H_i, 0), 0 where N.L_i <= 0,
f_i the light's falloff at the shaded point) and one per light and triangle corner for Gouraud
shading (C = b_k Ii f_ik, B and f at vertex k, b_k the interpolation weight), since Gouraud
interpolates intensities linearly.

The geometric terms come from `diffphong`'s lighting module (`geometry`, `diffuse_sum`)
through the same per-face, per-vertex and per-pixel functions `diffphong.shade` uses, and
the model image combines them with `_lighting.combine`: one formula for both.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

import diffphong as dp
from diffphong.lighting import (
    diffuse_sum,
    face_geometry,
    front_facing,
    light_coefficients,
    pixel_samples,
    point_geometry,
    vertex_geometry,
)

from ._tiles import over_tiles, rows_slice, tile_rows, untile


# ln B where B = 0: exp(h LOG_ZERO) is exactly 0 for every h >= 1 (in float32 too), and so is
# its product with LOG_ZERO (the h derivative), with no mask.
LOG_ZERO = -1.0e4


def _log_of(base):
    positive = base > 0
    return jnp.where(positive, jnp.log(jnp.where(positive, base, 1)), jnp.asarray(LOG_ZERO, base.dtype))


class Terms(eqx.Module):
    """Material-independent terms for `P` pixels and `J` specular terms, pixels along the last axis.

    **Attributes:** `ambient` `(3, P)` = A, `diffuse` `(3, P)` = D, `coef` `(J, 3, P)` = C,
    `base` `(J, P)` = B (all zero on padding columns), and `log` `(J, P)` = ln B (`LOG_ZERO` where
    B = 0), computed from `base` unless given: a fit's terms are computed once per scene, its
    solves take a power `B^h` per pass from this logarithm. `tiles` (an int32 scalar, or
    `None`): for the rows of a size class (`fitting._tiles`), how many of its `TILES` tiles
    hold rows; passes over the rows then loop over those tiles only. `None`: one pass over all.
    """

    ambient: Float[Array, "3 P"]
    diffuse: Float[Array, "3 P"]
    coef: Float[Array, "J 3 P"]
    base: Float[Array, "J P"]
    log: Float[Array, "J P"]
    tiles: jax.Array | None

    def __init__(self, ambient, diffuse, coef, base, log=None, tiles=None):
        self.ambient, self.diffuse, self.coef, self.base = ambient, diffuse, coef, base
        self.log = _log_of(base) if log is None else log
        self.tiles = tiles

    @property
    def rows(self) -> int:
        """`P`, the number of pixels (the model image has `P` rows of RGB)."""
        return self.base.shape[-1]

    def _rows(self) -> tuple:
        return self.ambient, self.diffuse, self.coef, self.base, self.log

    def take(self, pixels) -> "Terms":
        """The terms at the given pixel indices (along the last axis), untiled."""
        return Terms(*(x[..., pixels] for x in self._rows()))

    def rows_slice(self, start, size: int) -> "Terms":
        """The terms of rows `start .. start + size` (`start` may be traced), untiled."""
        return Terms(*(jax.lax.dynamic_slice_in_dim(x, start, size, axis=x.ndim - 1) for x in self._rows()))

    def astype(self, dtype) -> "Terms":
        """The terms in `dtype`, `log` taken again from the cast `base`."""
        return Terms(*(x.astype(dtype) for x in (self.ambient, self.diffuse, self.coef, self.base)), tiles=self.tiles)

    def over_rows(self, fn, *rows_first):
        """`fn(terms, *rows_first)` over all rows: in one pass where `tiles` is `None`, else tile by
        tile (`fitting._tiles.over_tiles`) over the tiles that hold rows.

        `rows_first`: `(P, ...)` arrays (or `None`) sliced with the terms. `fn` returns `(rows,
        sums, peaks)` as `over_tiles` reads them (rows on the last axis); tiled, the rows come
        back tile-major (`untile` makes them `(..., P)`).
        """
        if self.tiles is None:
            return fn(self, *rows_first)
        tile = tile_rows(self.rows)

        def piece(start):
            return fn(self.rows_slice(start, tile), *(rows_slice(x, start, tile, 0) for x in rows_first))

        return over_tiles(piece, self.tiles, tile, self.rows)

    def untile(self, x):
        """Rows as `over_rows` returned them, as `(..., P)` row-major."""
        return x if self.tiles is None else untile(x)


class LogBase(eqx.Module):
    """`L = ln B` `(J, P)` (`LOG_ZERO` where `B = 0`), for the powers `B^h` of many h."""

    log: jax.Array

    def power(self, h) -> jax.Array:
        """`B^h` for `h >= 1` (0 where `B = 0`): `diffphong.lighting.safe_pow` from the logarithm taken once."""
        return jnp.exp(h * self.log)


def log_base(terms: Terms) -> LogBase:
    """The terms' logarithm (`Terms.log`, computed with them: no work here)."""
    return LogBase(terms.log)


def _terms(n_dot_l, base, coef, ambient) -> Terms:
    """Terms from per-pixel geometry `(J, P)` and coefficients `(J, 3, P)` (or `(J, 3, 1)`)."""
    p = base.shape[-1]
    coef = jnp.broadcast_to(coef, (base.shape[0], 3, p))
    amb = jnp.broadcast_to(ambient[:, None], (3, p))
    return Terms(ambient=amb, diffuse=diffuse_sum(coef, n_dot_l), coef=coef, base=base)


def shading_terms(fragments: dp.Fragments, scene: dp.Scene, pixels, options: dp.RenderOptions) -> Terms:
    """The terms at the flat pixel indices `pixels` (row-major into `(H, W)`), all covered.

    Evaluates exactly what `diffphong.shade` evaluates with `options`, split at the material.
    """
    face, bary = pixel_samples(fragments, options.interpolation)
    return pixel_terms(scene_geometry(scene, options), scene, face[pixels], bary[:, pixels], options,
                       covered=fragments.mask.reshape(-1)[pixels])


def scene_geometry(scene: dp.Scene, options: dp.RenderOptions, visible=None) -> tuple:
    """The per-face or per-vertex part of `shading_terms` (flat: each face's `(n_dot_l, base, weight)`;
    Gouraud: each vertex's, front and back, and which faces face the camera; Phong: which faces
    face the camera where two-sided), computed once for any number of pixel tiles. `visible`: with
    `options.shadows`, the visibility computed beforehand (flat: `(M, F)`; Gouraud: front and back
    `(M, V)`, back `None` unless two-sided; `diffphong.lighting.face_visibility`, `vertex_visibility`)."""
    if options.shading == "flat":
        return face_geometry(scene, options, visible=visible)
    if options.shading == "phong":
        return (front_facing(scene),) if options.two_sided else ()
    front_vis, back_vis = (None, None) if visible is None else visible
    front = vertex_geometry(scene, options, visible=front_vis)
    back = vertex_geometry(scene, options, flip=True, visible=back_vis) if options.two_sided else None
    return front, back, front_facing(scene) if options.two_sided else None


def pixel_terms(geometry: tuple, scene: dp.Scene, face, bary, options: dp.RenderOptions, covered=None,
                visible=None) -> Terms:
    """`shading_terms` at points of faces `face` `(P,)` with barycentrics `bary` `(3, P)` (those of
    `options.interpolation`), from the per-scene part `geometry` (`scene_geometry`). `covered` `(P,)`:
    the points whose terms are kept (shadow rays are cast there only; default all). `visible` `(M, P)`:
    Phong shading's visibility there, computed beforehand (`diffphong.lighting.point_visibility`)."""
    intensity = scene.lights.intensity
    if options.shading == "flat":
        n_dot_l, base, weight = (x[:, face] for x in geometry)
        return _terms(n_dot_l, base, light_coefficients(intensity, weight), scene.ambient)
    if options.shading == "phong":
        n_dot_l, base, weight = point_geometry(scene, face, bary, options, facing=geometry[0] if geometry else None,
                                               covered=covered, visible=visible)
        return _terms(n_dot_l, base, light_coefficients(intensity, weight), scene.ambient)
    front, back, facing = geometry
    facing = None if facing is None else facing[face][None]
    n_dot_l, base, coef = [], [], []
    for k in range(3):  # one block of M terms per triangle corner: j = k M + i
        vertex = scene.mesh.faces[face, k]
        nl_k, base_k, weight_k = (x[:, vertex] for x in front)
        if back is not None:  # the back's own weight: its shadow rays were cast where its normal faces the light
            nl_k = jnp.where(facing, nl_k, back[0][:, vertex])
            base_k = jnp.where(facing, base_k, back[1][:, vertex])
            weight_k = jnp.where(facing, weight_k, back[2][:, vertex])
        n_dot_l.append(nl_k)
        base.append(base_k)
        coef.append(light_coefficients(intensity, bary[k][None] * weight_k))
    return _terms(jnp.concatenate(n_dot_l), jnp.concatenate(base), jnp.concatenate(coef), scene.ambient)


def select_rows(which, a: Terms, b: Terms) -> Terms:
    """`a`'s rows where `which` `(P,)`, else `b`'s; the one with fewer terms `J` padded with zero terms."""
    j = max(a.base.shape[0], b.base.shape[0])

    def pad(x):
        return jnp.pad(x, [(0, j - x.shape[0])] + [(0, 0)] * (x.ndim - 1))

    a, b = (Terms(t.ambient, t.diffuse, pad(t.coef), pad(t.base)) for t in (a, b))  # log from the padded base
    return jax.tree.map(lambda x, y: jnp.where(which, x, y), a, b)
