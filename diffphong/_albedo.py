"""Diffuse reflectance that varies over the surface: one colour per part, per vertex, or a texture.

An `Albedo` stands in `Material.rd`. Every kind is a set of `K` RGB values `a_k` and, at each
shaded point x, a few weights `w_k(x)`: `rd(x) = sum_k w_k(x) a_k`, linear in the values
(`weights` gives the indices and weights; at most 1, 3 or 4 a point), so the image is linear
in the albedo for a fixed `h` and the fitter can treat the values as one block of unknowns.

- `Albedo.parts(labels, colours)`: face f has colour `colours[labels[f]]` (one weight).
- `Albedo.vertices(colours)`: colours at the vertices, interpolated with the barycentrics (three).
- `Albedo.texture(image, uv)`: an `(Ht, Wt, 3)` image sampled bilinearly (four) at the point's
  texture coordinates, interpolated from its face's corners. `uv` is `(V, 2)` per vertex or
  `(F, 3, 2)` per face corner (a seam: the same vertex with other coordinates in another face).
  `(u, v) = (0, 0)` is the image's bottom-left corner and `(1, 1)` its top-right (OpenGL's and
  OBJ's convention; row 0 of the image is its top, as `read_image` gives it); texel `(i, j)`'s
  centre is at `((j + 0.5) / Wt, 1 - (i + 0.5) / Ht)`; outside `[0, 1]` the texture repeats
  (`wrap="repeat"`, OpenGL's `GL_REPEAT`) or its edge texels extend (`"clamp"`, `GL_CLAMP_TO_EDGE`).
  This is OpenGL's `GL_LINEAR` filter without mipmaps.

`ambient=True` ties the ambient reflectance to the albedo as OpenGL's `GL_MODULATE` does:
`ra(x) = ra * rd(x)` (`Material.ra` is then a factor); by default `ra` stays uniform.

Where each shading mode evaluates it (`diffphong.shade`): Phong shading per pixel. Gouraud
computes the lighting at the vertices and interpolates it; a per-vertex albedo enters there (its
colours are lit at the vertices, as OpenGL's per-vertex colours with `GL_COLOR_MATERIAL`), parts
and textures multiply the interpolated diffuse (and tied ambient) light per pixel (`GL_MODULATE`
with a separate specular colour). Flat shading lights each face at its centroid: parts take the
face's colour, vertex colours their mean (the centroid's value), a texture modulates per pixel.
"""

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ._errors import MaterialError, check_option

KINDS = ("parts", "vertices", "texture")
WRAPS = ("repeat", "clamp")


def _host(x, name: str, dtype=None) -> np.ndarray:
    if isinstance(x, jax.core.Tracer):
        raise MaterialError(f"Albedo checks {name} on the host, so it cannot be built under jit/vmap/grad;"
                            " build it outside and pass it in (its values are differentiable)")
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as e:
        raise MaterialError(f"albedo {name} must be an array: {e}") from e
    if a.dtype.kind not in "biuf":
        raise MaterialError(f"albedo {name} must hold numbers, got dtype {a.dtype}")
    return a if dtype is None else a.astype(dtype)


def _colours(x, name: str) -> np.ndarray:
    a = _host(x, name)
    a = a.astype(np.float64) if a.dtype.kind in "biu" else a
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise MaterialError(f"albedo {name} must have shape (K, 3) (RGB rows), got {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise MaterialError(f"albedo {name} must be finite and >= 0")
    return a


class Albedo(eqx.Module):
    """A diffuse reflectance `rd(x)` that varies over the surface (see the module's docstring).

    **Attributes:** `values` `(K, 3)`: the RGB values (parts, vertices, or texels row-major);
    `labels` `(F,)` (parts) or `uv` `(F, 3, 2)` (texture, per face corner); `kind`, `shape`
    (the texture's `(Ht, Wt)`), `wrap` and `ambient` are static.
    """

    values: Float[Array, "K 3"]
    labels: Int[Array, "F"] | None
    uv: Float[Array, "F 3 2"] | None
    kind: str = eqx.field(static=True)
    shape: tuple = eqx.field(static=True)
    wrap: str = eqx.field(static=True)
    ambient: bool = eqx.field(static=True)

    def __init__(self, kind, values, labels=None, uv=None, shape=(), wrap="repeat", ambient=False):
        """Use `Albedo.parts`, `Albedo.vertices` or `Albedo.texture`."""
        check_option("albedo kind", kind, KINDS)
        check_option("texture wrap", wrap, WRAPS)
        if not isinstance(ambient, bool):
            raise MaterialError(f"ambient must be True or False, got {ambient!r}")
        self.kind, self.shape, self.wrap, self.ambient = kind, tuple(shape), wrap, ambient
        self.values = values if isinstance(values, (jax.Array, jax.core.Tracer)) else jnp.asarray(values)
        self.labels, self.uv = labels, uv

    @classmethod
    def parts(cls, labels: ArrayLike, colours: ArrayLike, *, ambient: bool = False) -> "Albedo":
        """One colour per part: `labels` `(F,)` integers in `[0, K)` give each face its part, `colours`
        `(K, 3)` (or `(K,)` gray) the parts' colours."""
        c = _host(colours, "colours")
        colours = _colours(c[:, None].repeat(3, 1) if c.ndim == 1 else c, "colours")
        labels = _host(labels, "labels")
        if labels.ndim != 1 or labels.size == 0:
            raise MaterialError(f"albedo labels must have shape (F,) (one part a face), got {labels.shape}")
        if labels.dtype.kind == "f" and not np.all(labels == np.round(labels)):
            raise MaterialError("albedo labels must be integers")
        labels = labels.astype(np.int64)
        if labels.min() < 0 or labels.max() >= len(colours):
            bad = int(np.flatnonzero((labels < 0) | (labels >= len(colours)))[0])
            raise MaterialError(f"albedo labels must lie in [0, {len(colours)}) for {len(colours)} colours;"
                                f" face {bad} has label {int(labels[bad])}")
        return cls("parts", colours, labels=jnp.asarray(labels.astype(np.int32)), ambient=ambient)

    @classmethod
    def vertices(cls, colours: ArrayLike, *, ambient: bool = False) -> "Albedo":
        """One colour per vertex, `(V, 3)`, interpolated over each face with its barycentrics."""
        return cls("vertices", _colours(colours, "colours"), ambient=ambient)

    @classmethod
    def texture(cls, image: ArrayLike, uv: ArrayLike, faces: ArrayLike | None = None, *,
                wrap: Literal["repeat", "clamp"] = "repeat", ambient: bool = False) -> "Albedo":
        """A texture `image` `(Ht, Wt, 3)` (linear RGB; `read_image` decodes an 8-bit sRGB file) sampled
        bilinearly at texture coordinates `uv`: `(F, 3, 2)` per face corner, or `(V, 2)` per vertex
        with the mesh's `faces` `(F, 3)`."""
        check_option("texture wrap", wrap, WRAPS)
        img = _host(image, "texture image")
        if img.dtype.kind in "biu":
            raise MaterialError(f"the texture image holds integers (dtype {img.dtype}): give linear floats (read_image"
                                " decodes an 8-bit sRGB file to them)")
        if img.ndim == 2:
            img = img[:, :, None].repeat(3, 2)
        if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
            raise MaterialError(f"a texture image must have shape (Ht, Wt, 3) (or (Ht, Wt) gray), got {img.shape}")
        values = _colours(img.reshape(-1, 3), "texture image")
        uv = _host(uv, "uv")
        if uv.ndim == 2:
            if faces is None:
                raise MaterialError("per-vertex uv (V, 2) needs the mesh's faces: Albedo.texture(image, uv, mesh.faces)")
            if uv.shape[1] != 2:
                raise MaterialError(f"uv must have shape (V, 2) or (F, 3, 2), got {uv.shape}")
            f = _host(faces, "faces").astype(np.int64)
            if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(uv):
                raise MaterialError(f"faces {f.shape} index past the {len(uv)} uv rows: the uv do not belong to this mesh")
            uv = uv[f]
        if uv.ndim != 3 or uv.shape[1:] != (3, 2) or uv.shape[0] == 0:
            raise MaterialError(f"uv must have shape (V, 2) or (F, 3, 2), got {uv.shape}")
        if not np.all(np.isfinite(uv)):
            raise MaterialError("uv must be finite")
        uv = uv.astype(np.float64) if uv.dtype.kind in "biu" else uv
        return cls("texture", values, uv=jnp.asarray(uv), shape=img.shape[:2], wrap=wrap, ambient=ambient)

    @property
    def size(self) -> int:
        """`K`, the number of RGB values."""
        return self.values.shape[0]

    def with_values(self, values: Float[Array, "K 3"]) -> "Albedo":
        """The same map with other values (e.g. a fit's), `(K, 3)`."""
        return eqx.tree_at(lambda a: a.values, self, values)

    def image(self) -> Float[Array, "Ht Wt 3"]:
        """A texture's values as its `(Ht, Wt, 3)` image."""
        if self.kind != "texture":
            raise MaterialError(f"an albedo of {self.kind} has no image; its values are (K, 3)")
        return self.values.reshape(self.shape + (3,))

    def check(self, num_vertices: int, num_faces: int) -> None:
        """Raise `MaterialError` where the map does not fit a mesh of these sizes."""
        if self.kind == "vertices" and self.size != num_vertices:
            raise MaterialError(f"a per-vertex albedo has {self.size} colours for a mesh of {num_vertices} vertices")
        rows = {"parts": self.labels, "texture": self.uv}.get(self.kind)
        if rows is not None and rows.shape[0] != num_faces:
            what = "labels" if self.kind == "parts" else "uv rows"
            raise MaterialError(f"the albedo has {rows.shape[0]} {what} for a mesh of {num_faces} faces")


def weights(albedo: Albedo, faces: Int[Array, "F 3"], face: Int[Array, "P"], bary: Float[Array, "3 P"]
            ) -> tuple[Int[Array, "J P"], Float[Array, "J P"]]:
    """`rd(x) = sum_j w_j a_{k_j}` at `P` points given by their face and barycentrics: `(k, w)`, each
    `(J, P)` with `J` = 1 (parts), 3 (vertices) or 4 (texture)."""
    if albedo.kind == "parts":
        k = jnp.take(albedo.labels, face, mode="clip")[None]
        return k, jnp.ones(k.shape, bary.dtype)
    if albedo.kind == "vertices":
        return jnp.stack([jnp.take(faces[:, c], face, mode="clip") for c in range(3)]), bary
    corners = jnp.take(albedo.uv, face, axis=0, mode="clip")  # (P, 3, 2)
    uv = sum(bary[c][:, None] * corners[:, c] for c in range(3))  # (P, 2)
    ht, wt = albedo.shape
    x = uv[:, 0] * wt - 0.5  # texel centres at integers
    y = (1 - uv[:, 1]) * ht - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)

    def index(i, n):
        return jnp.mod(i, n) if albedo.wrap == "repeat" else jnp.clip(i, 0, n - 1)

    cols, rows = (index(x0, wt), index(x0 + 1, wt)), (index(y0, ht), index(y0 + 1, ht))
    k = jnp.stack([rows[a] * wt + cols[b] for a in (0, 1) for b in (0, 1)])
    w = jnp.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx])
    return k, w.astype(bary.dtype)


def evaluate(albedo: Albedo, faces: Int[Array, "F 3"], face: Int[Array, "P"], bary: Float[Array, "3 P"]
             ) -> Float[Array, "3 P"]:
    """`rd(x)` `(3, P)` at points given by their face and barycentrics."""
    k, w = weights(albedo, faces, face, bary)
    out = jnp.zeros((3, face.shape[0]), jnp.result_type(albedo.values, w))
    for j in range(k.shape[0]):
        out = out + w[j][None] * jnp.take(albedo.values, k[j], axis=0, mode="clip").T
    return out


def spherical_uv(vertices: ArrayLike, faces: ArrayLike, centre: ArrayLike | None = None) -> np.ndarray:
    """Texture coordinates `(F, 3, 2)` for a mesh without its own: the direction from `centre` (default: the
    vertices' bounding-box centre) in longitude `u = atan2(x, z) / 2 pi + 0.5` and latitude
    `v = asin(y / r) / pi + 0.5` (+y up). A face across the longitude seam gets corners past `u = 1`
    (the texture repeats), so no face spans the whole texture; a corner at a pole takes its face's other
    corners' mean longitude (faces there are still stretched)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    c = (v.min(0) + v.max(0)) / 2 if centre is None else np.asarray(centre, np.float64)
    d = v - c
    r = np.maximum(np.linalg.norm(d, axis=1), 1e-300)
    u = np.arctan2(d[:, 0], d[:, 2]) / (2 * np.pi) + 0.5
    lat = np.arcsin(np.clip(d[:, 1] / r, -1, 1)) / np.pi + 0.5
    cu, pole = u[f], (np.hypot(d[:, 0], d[:, 2]) <= 1e-9 * r)[f]
    ref = np.where(pole, np.nan, cu)
    wrapped = np.nanmax(ref, 1, keepdims=True) - np.nanmin(ref, 1, keepdims=True) > 0.5
    cu = np.where(wrapped & (cu < 0.5), cu + 1, cu)
    # A corner at a pole has no longitude: it takes the mean of its face's other corners.
    others = np.where(pole, 0, cu).sum(1, keepdims=True) / np.maximum((~pole).sum(1, keepdims=True), 1)
    return np.stack([np.where(pole, others, cu), lat[f]], axis=-1)
