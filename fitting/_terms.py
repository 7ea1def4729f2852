"""What a fit precomputes once: per-pixel terms of the image model that do not depend on the material.

For every covered pixel p and channel c the rendered image is

    I_pc = A_pc ra_c + D_pc rd_c + rs_c S_pc(h),   S_pc(h) = sum_j C_pjc B_pj^h

where A = Ia, D = sum_i Ii max(N.L_i, 0), and the `J` specular terms are one per light
for phong/flat shading (C = Ii, B = max(R_i.E, 0) or max(N.H_i, 0), 0 where N.L_i <= 0) and
one per light and triangle corner for Gouraud shading (C = w_k Ii, B the base at vertex
k, w_k the interpolation weight), since Gouraud interpolates intensities linearly.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import diffphong as dp
from diffphong._camera import normalize
from diffphong._shading import front_facing, interpolate, light_geometry


class Terms(eqx.Module):
    """Material-independent terms for `P` pixels and `J` specular terms.

    **Attributes:** `ambient` `(P, 3)` = A, `diffuse` `(P, 3)` = D, `coef` `(P, J, 3)` = C,
    `base` `(P, J)` = B (all zero on padding rows).
    """

    ambient: Float[Array, "P 3"]
    diffuse: Float[Array, "P 3"]
    coef: Float[Array, "P J 3"]
    base: Float[Array, "P J"]


def _pixel_terms(n_dot_l, base, intensity, ambient, weight=None):
    """Terms from per-point geometry `(P, K, M)` with interpolation weights `(P, K)`."""
    p, k, m = n_dot_l.shape
    if weight is None:
        weight = jnp.ones((p, k), n_dot_l.dtype)
    diffuse = jnp.einsum("pk,pkm,mc->pc", weight, jnp.maximum(n_dot_l, 0), intensity)
    coef = (weight[:, :, None, None] * intensity[None, None]).reshape(p, k * m, 3)
    amb = jnp.broadcast_to(ambient[None], (p, 3))
    return Terms(ambient=amb, diffuse=diffuse, coef=coef, base=base.reshape(p, k * m))


def shading_terms(
    fragments: dp.Fragments,
    scene: dp.Scene,
    pixels: np.ndarray,
    shading: str = "phong",
    specular: str = "phong",
    interpolation: str = "perspective",
    two_sided: bool = False,
) -> Terms:
    """The terms at the flat pixel indices `pixels` (row-major into `(H, W)`), all covered.

    Evaluates exactly what `diffphong.shade` evaluates, split at the material.
    """
    mesh, camera, lights = scene.mesh, scene.camera, scene.lights
    face = fragments.face_id.reshape(-1)[pixels]
    facing = front_facing(scene)
    if shading == "flat":
        v, f = mesh.vertices, mesh.faces
        centroid = jnp.mean(v[f], axis=1)
        normal = dp.face_normals(v, f)
        if two_sided:
            normal = jnp.where(facing[:, None], normal, -normal)
        nl, base = light_geometry(centroid, normal, camera.view_direction(centroid), lights, specular)
        return _pixel_terms(nl[face][:, None], base[face][:, None], lights.intensity, scene.ambient)
    bary = (fragments.bary if interpolation == "perspective" else fragments.bary_screen).reshape(-1, 3)[pixels]
    if shading == "gouraud":
        v, n = mesh.vertices, mesh.vertex_normals
        view = camera.view_direction(v)
        corner = mesh.faces[face]  # (P, 3)
        nl, base = light_geometry(v, n, view, lights, specular)
        nl, base = nl[corner], base[corner]
        if two_sided:
            nl_b, base_b = light_geometry(v, -n, view, lights, specular)
            front = facing[face][:, None, None]
            nl = jnp.where(front, nl, nl_b[corner])
            base = jnp.where(front, base, base_b[corner])
        return _pixel_terms(nl, base, lights.intensity, scene.ambient, bary)
    attr = jnp.concatenate([mesh.vertices, mesh.vertex_normals], axis=-1)
    both = interpolate(attr, fragments, mesh.faces, interpolation).reshape(-1, 6)[pixels]
    position, normal = both[:, :3], normalize(both[:, 3:])
    if two_sided:
        normal = jnp.where(facing[face][:, None], normal, -normal)
    nl, base = light_geometry(position, normal, camera.view_direction(position), lights, specular)
    return _pixel_terms(nl[:, None], base[:, None], lights.intensity, scene.ambient)


def concatenate(terms: list[Terms], rows: int) -> Terms:
    """Stack the terms of several views, padding `J` with zero terms and `P` to `rows`."""
    j = max(t.base.shape[1] for t in terms)

    def pad(x, axis1):
        widths = [(0, 0)] * x.ndim
        if axis1:
            widths[1] = (0, j - x.shape[1])
        return jnp.pad(x, widths)

    out = Terms(
        ambient=jnp.concatenate([t.ambient for t in terms]),
        diffuse=jnp.concatenate([t.diffuse for t in terms]),
        coef=jnp.concatenate([pad(t.coef, True) for t in terms]),
        base=jnp.concatenate([pad(t.base, True) for t in terms]),
    )
    extra = rows - out.ambient.shape[0]
    return Terms(*(jnp.pad(x, [(0, extra)] + [(0, 0)] * (x.ndim - 1)) for x in (out.ambient, out.diffuse, out.coef, out.base)))
