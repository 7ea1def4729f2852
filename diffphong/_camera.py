"""Cameras: the gluLookAt frame and a perspective or orthographic projection to pixels."""

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._constants import MAX_PIXELS, PROJECTIONS
from ._errors import CameraError, check_option
from ._math import expand as expand, normalize as normalize


def _as_float(x, dtype=None) -> Array:
    """A float array; Python scalars lose their weak type so that jit caches do not split."""
    if not isinstance(x, (jax.Array, jax.core.Tracer)):
        host = np.asarray(x, dtype=dtype)
        if host.dtype.kind in "biuf":  # numbers: convert on the host (jnp.asarray compiles a program for it)
            return jax.device_put(host if host.dtype.kind == "f" else host.astype(np.float64))
    x = jnp.asarray(x, dtype=dtype)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return jnp.asarray(x, dtype=x.dtype)


def _concrete(*xs) -> bool:
    try:
        for x in xs:
            np.asarray(x)
    except Exception:  # a tracer: values are not known at trace time
        return False
    return True


class Camera(eqx.Module):
    """A pinhole (or orthographic) camera in the gluLookAt convention.

    The frame is forward `f = normalize(target - eye)`, right `s = normalize(f x up)`,
    true up `u = s x f`. The image has `height` rows and `width` columns, row 0 at the
    top; pixel `(i, j)` is sampled at its centre, NDC `x = 2 (j + 0.5) / W - 1`,
    `y = 1 - 2 (i + 0.5) / H` (OpenGL's image with its rows flipped).

    **Attributes:**

    - `eye`, `target`, `up`: `(3,)` world-space points/direction.
    - `fov_y`: vertical field of view in degrees (perspective).
    - `ortho_height`: world-space height of the view (orthographic).
    - `near`: distance of the near plane; triangles reaching in front of it are culled.
    - `width`, `height`: image size in pixels (static).
    - `projection`: `"perspective"` or `"orthographic"` (static).
    """

    eye: Float[Array, "3"]
    target: Float[Array, "3"]
    up: Float[Array, "3"]
    fov_y: Float[Array, ""]
    ortho_height: Float[Array, ""]
    near: Float[Array, ""]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    projection: str = eqx.field(static=True)

    def __init__(
        self,
        eye: ArrayLike,
        target: ArrayLike,
        up: ArrayLike = (0.0, 1.0, 0.0),
        fov_y: ArrayLike = 45.0,
        width: int = 256,
        height: int = 256,
        projection: Literal["perspective", "orthographic"] = "perspective",
        ortho_height: ArrayLike = 2.0,
        near: ArrayLike = 1e-3,
    ):
        check_option("projection", projection, PROJECTIONS)
        for name, n in (("width", width), ("height", height)):
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
                raise CameraError(f"image {name} must be a positive integer, got {n!r}")
        if int(width) * int(height) > MAX_PIXELS:
            raise CameraError(f"image size {width}x{height} exceeds {MAX_PIXELS} pixels (int32 pixel indices)")
        eye, target, up = (_as_float(v) for v in (eye, target, up))
        for name, v in (("eye", eye), ("target", target), ("up", up)):
            if v.shape != (3,):
                raise CameraError(f"camera {name} must have shape (3,), got {v.shape}")
        if _concrete(eye, target, up, fov_y, ortho_height, near):
            e, t, u = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
            if not (np.all(np.isfinite(e)) and np.all(np.isfinite(t)) and np.all(np.isfinite(u))):
                raise CameraError("camera eye, target and up must be finite")
            f = t - e
            if np.linalg.norm(f) <= 1e-12 * max(1.0, np.linalg.norm(e)):
                raise CameraError(f"camera eye == target ({e.tolist()}): no view direction")
            f = f / np.linalg.norm(f)
            if np.linalg.norm(u) == 0 or np.linalg.norm(np.cross(f, u / np.linalg.norm(u))) < 1e-6:
                raise CameraError("camera up is zero or parallel to the view direction (target - eye)")
            fov = float(np.asarray(fov_y))
            if projection == "perspective" and not 0.0 < fov < 180.0:
                raise CameraError(f"fov_y must be in (0, 180) degrees, got {fov}")
            if projection == "orthographic" and not float(np.asarray(ortho_height)) > 0:
                raise CameraError(f"ortho_height must be positive, got {float(np.asarray(ortho_height))}")
            if not float(np.asarray(near)) > 0:
                raise CameraError(f"near must be positive, got {float(np.asarray(near))}")
        self.eye, self.target, self.up = eye, target, up
        self.fov_y = _as_float(fov_y, eye.dtype)
        self.ortho_height = _as_float(ortho_height, eye.dtype)
        self.near = _as_float(near, eye.dtype)
        self.width, self.height = int(width), int(height)
        self.projection = projection

    @classmethod
    def look_at(
        cls,
        eye: ArrayLike,
        target: ArrayLike,
        up: ArrayLike = (0.0, 1.0, 0.0),
        fov_y: ArrayLike = 45.0,
        width: int = 256,
        height: int = 256,
    ) -> "Camera":
        """A perspective camera at `eye` looking at `target` (gluLookAt + gluPerspective)."""
        return cls(eye, target, up, fov_y, width, height, "perspective")

    @classmethod
    def orthographic(
        cls,
        eye: ArrayLike,
        target: ArrayLike,
        up: ArrayLike = (0.0, 1.0, 0.0),
        ortho_height: ArrayLike = 2.0,
        width: int = 256,
        height: int = 256,
    ) -> "Camera":
        """An orthographic camera: the view is `ortho_height` world units tall, viewer at infinity."""
        return cls(eye, target, up, 45.0, width, height, "orthographic", ortho_height)

    @property
    def shape(self) -> tuple[int, int]:
        """`(height, width)` of the image."""
        return (self.height, self.width)

    def frame(self) -> tuple[Float[Array, "3"], Float[Array, "3"], Float[Array, "3"]]:
        """The orthonormal frame `(s, u, f)`: right, true up, forward."""
        f = normalize(self.target - self.eye)
        s = normalize(jnp.cross(f, self.up))
        return s, jnp.cross(s, f), f

    def to_pixels(self, points: Float[Array, "... 3"], size=None) -> tuple[Array, Array, Array]:
        """Project world points to pixel coordinates.

        `size`: `(width, height)` of the image in place of the camera's own (may be traced:
        one program for images of any size, as `fitting`'s size classes run).

        **Returns:** `(x, y, w)`: continuous pixel coordinates (`x` along columns, `y` down
        the rows, pixel centres at `+0.5`) and the depth `w` along the forward axis (the
        clip-space w of OpenGL for a perspective camera).
        """
        width, height = (self.width, self.height) if size is None else size
        s, u, f = self.frame()
        d = points - expand(self.eye, points.ndim)
        xs, ys, w = d @ s, d @ u, d @ f
        if self.projection == "perspective":
            t = jnp.tan(jnp.deg2rad(self.fov_y) / 2)
            aspect = width / height
            safe_w = jnp.where(jnp.abs(w) > 1e-30, w, 1e-30)
            x_ndc = xs / (safe_w * t * aspect)
            y_ndc = ys / (safe_w * t)
        else:
            half = self.ortho_height / 2
            x_ndc = xs / (half * width / height)
            y_ndc = ys / half
        x = (x_ndc + 1) * (width / 2)
        y = (1 - y_ndc) * (height / 2)
        return x, y, w

    def view_direction(self, points: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
        """Unit vector E from each point towards the viewer (constant `-f` when orthographic)."""
        if self.projection == "perspective":
            return normalize(expand(self.eye, points.ndim) - points)
        _, _, f = self.frame()
        return jnp.broadcast_to(-f, points.shape)
