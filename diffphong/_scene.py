"""Point lights, the Phong material, and the scene that ties a mesh, camera and lights together."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._albedo import Albedo
from ._camera import Camera, _as_float, _concrete
from ._errors import DiffPhongError, LightError, MaterialError
from ._mesh import Mesh


def _rgb(x, name: str, error: type[DiffPhongError]) -> Float[Array, "3"]:
    """A scalar (white) or RGB value as a `(3,)` array."""
    try:
        host = None if isinstance(x, (jax.Array, jax.core.Tracer)) else np.asarray(x)
        if host is not None and host.dtype.kind in "biuf" and host.shape in ((), (1,)):
            x = host  # broadcast on the host: one transfer (below), not two
        else:
            x = _as_float(x)
    except (TypeError, ValueError) as e:
        raise error(f"{name} must be a number or an RGB 3-vector: {e}") from e
    if x.shape not in ((), (1,), (3,)):
        raise error(f"{name} must be a scalar or an RGB 3-vector, got shape {x.shape}")
    return x if x.shape == (3,) else _reshaped(x, (3,))


def _reshaped(x, shape: tuple):
    """`x` (one element, or `shape`'s) as `shape`: on the host for a concrete value (an eager
    device op compiles a program in a fresh process), traced inside `jax.jit`."""
    if isinstance(x, jax.core.Tracer):
        return jnp.broadcast_to(x.reshape(-1), shape)
    host = np.broadcast_to(np.asarray(x).reshape(-1), shape)
    return jax.device_put(host if host.dtype.kind == "f" else host.astype(np.float64))


class PointLights(eqx.Module):
    """`M` point lights.

    **Attributes:**

    - `position`: `(M, 3)` world-space positions.
    - `intensity`: `(M, 3)` RGB intensities `Ii` (a `(M,)` input is white light, broadcast
      to RGB).
    - `attenuation`: `(M, 3)` distance falloff `(kc, kl, kq)` per light: light i reaches a
      point at distance d with `Ii / (kc + kl d + kq d^2)` (OpenGL's `GL_CONSTANT_ATTENUATION`,
      `GL_LINEAR_ATTENUATION`, `GL_QUADRATIC_ATTENUATION`). A `(3,)` input applies to every
      light. The default `(1, 0, 0)` is no falloff (the seed's model); `(0, 0, 1)` is the
      inverse-square law of a physical point light (Mitsuba's `point` emitter). Each must be
      finite and >= 0, not all three 0.
    """

    position: Float[Array, "M 3"]
    intensity: Float[Array, "M 3"]
    attenuation: Float[Array, "M 3"]

    def __init__(self, position: ArrayLike, intensity: ArrayLike = 1.0, attenuation: ArrayLike = (1.0, 0.0, 0.0)):
        try:
            position, intensity = _as_float(position), _as_float(intensity)
        except (TypeError, ValueError) as e:
            raise LightError(f"light positions and intensities must be numeric arrays: {e}") from e
        if position.ndim == 1 and position.shape == (3,):
            position = position[None]
        if position.ndim != 2 or position.shape[1] != 3 or position.shape[0] == 0:
            raise LightError(f"light positions must have shape (M, 3) with M >= 1, got {position.shape}")
        m = position.shape[0]
        if intensity.ndim == 0:
            intensity = jnp.broadcast_to(intensity, (m, 3))
        elif intensity.shape == (m,):
            intensity = jnp.broadcast_to(intensity[:, None], (m, 3))
        elif intensity.shape == (3,) and m != 3:
            intensity = jnp.broadcast_to(intensity[None], (m, 3))
        elif intensity.shape != (m, 3):
            raise LightError(
                f"light intensities must have shape ({m},) or ({m}, 3) for {m} light(s), "
                f"got {intensity.shape}"
            )
        if _concrete(position, intensity):
            if not np.all(np.isfinite(np.asarray(position))):
                raise LightError("light positions must be finite")
            i = np.asarray(intensity)
            if not np.all(np.isfinite(i)) or np.any(i < 0):
                raise LightError("light intensities must be finite and non-negative")
        self.position, self.intensity = position, intensity
        self.attenuation = _attenuation(attenuation, m, position.dtype)

    @property
    def num_lights(self) -> int:
        return self.position.shape[0]


def attenuation_problem(values: np.ndarray) -> str:
    """What is wrong with host attenuation values `(..., 3)` (`(kc, kl, kq)` rows), or "" if nothing."""
    if not np.all(np.isfinite(values)) or np.any(values < 0):
        return f"(kc, kl, kq) must be finite and >= 0, got {values.tolist()}"
    if np.any(np.all(values.reshape(-1, 3) == 0, axis=1)):
        return ("(kc, kl, kq) must not be all 0 (no light would reach any point); (1, 0, 0) is no falloff,"
                " (0, 0, 1) the inverse-square law")
    return ""


def _attenuation(attenuation, m: int, dtype) -> Float[Array, "M 3"]:
    """`PointLights.attenuation` as `(M, 3)`: host values checked and given the positions' dtype
    (so a float32 scene renders in float32); a traced or device array taken as given."""
    if isinstance(attenuation, (jax.Array, jax.core.Tracer)):
        a = attenuation
    else:
        try:
            a = np.asarray(attenuation)
            if a.dtype.kind not in "biuf":
                raise TypeError(f"dtype {a.dtype} is not numeric")
        except (TypeError, ValueError) as e:
            raise LightError(f"light attenuation must be numbers (kc, kl, kq): {e}") from e
    if a.shape not in ((3,), (m, 3)):
        raise LightError(f"light attenuation must have shape (3,) (kc, kl, kq for every light) or ({m}, 3) for"
                         f" {m} light(s), got {a.shape}")
    problem = attenuation_problem(np.asarray(a)) if _concrete(a) else ""
    if problem:
        raise LightError(f"light attenuation {problem}")
    if isinstance(a, np.ndarray):
        a = np.broadcast_to(a.astype(dtype), (m, 3))
        return _to_device(a)[0]
    a = a if a.dtype == dtype else a.astype(dtype)
    return a if a.shape == (m, 3) else jnp.broadcast_to(a, (m, 3))


class Material(eqx.Module):
    """The Phong material: ambient `ra`, diffuse `rd`, specular `rs` reflectances and shininess `h`.

    `ra`, `rd`, `rs` are scalars (gray) or RGB 3-vectors, stored as `(3,)`; `h >= 1` is a
    scalar. `rd` may instead be a `diffphong.Albedo` that varies over the surface (one colour per
    part, per vertex, or a texture; with `Albedo(..., ambient=True)` `ra` multiplies it). Negative, NaN or infinite values and `h < 1` raise `MaterialError` when the
    values are known (outside `jax.jit`); inside a trace they are taken as given.
    """

    ra: Float[Array, "3"]
    rd: Float[Array, "3"] | Albedo
    rs: Float[Array, "3"]
    h: Float[Array, ""]

    def __init__(self, ra: ArrayLike, rd: ArrayLike | Albedo, rs: ArrayLike = 0.0, h: ArrayLike = 1.0):
        if isinstance(rd, Albedo):
            self.__init__(ra, 0.0, rs, h)  # the uniform fields, checked as always; then the map in rd's place
            self.rd = rd
            return
        if not any(isinstance(x, (jax.Array, jax.core.Tracer)) for x in (ra, rd, rs, h)):
            # Host numbers (a fit's answer, a study's grid): checked on the host, one transfer.
            self.ra, self.rd, self.rs, self.h = _host_material(ra, rd, rs, h)
            return
        self.ra = _rgb(ra, "ra", MaterialError)
        self.rd = _rgb(rd, "rd", MaterialError)
        self.rs = _rgb(rs, "rs", MaterialError)
        h = _as_float(h)
        if h.shape not in ((), (1,)):
            raise MaterialError(f"h must be a scalar, got shape {h.shape}")
        self.h = h if h.shape == () else _reshaped(h, ())
        if _concrete(self.ra, self.rd, self.rs, self.h):
            _check_values(*(np.asarray(getattr(self, name)) for name in ("ra", "rd", "rs", "h")))

    def to_dict(self) -> dict:
        """Plain Python values: scalars where all three channels agree, else RGB lists."""

        def value(x):
            if isinstance(x, Albedo):
                return {"albedo": x.kind, "size": x.size}
            x = np.asarray(x, dtype=np.float64)
            return float(x[0]) if x.ndim and np.all(x == x[0]) else x.tolist()

        return {"ra": value(self.ra), "rd": value(self.rd), "rs": value(self.rs), "h": float(self.h)}


def _host_material(ra, rd, rs, h) -> tuple:
    """`Material`'s fields from host values, checked as `Material` checks them, in one `device_put`."""
    out = []
    for name, x in (("ra", ra), ("rd", rd), ("rs", rs)):
        try:
            v = np.asarray(x)
            v = v.astype(np.float64) if v.dtype.kind in "biu" else v
            if v.dtype.kind != "f":
                raise TypeError(f"dtype {v.dtype} is not numeric")
        except (TypeError, ValueError) as e:
            raise MaterialError(f"{name} must be a number or an RGB 3-vector: {e}") from e
        if v.shape not in ((), (1,), (3,)):
            raise MaterialError(f"{name} must be a scalar or an RGB 3-vector, got shape {v.shape}")
        out.append(np.broadcast_to(v.reshape(-1), (3,)))
    hv = np.asarray(h)
    hv = hv.astype(np.float64) if hv.dtype.kind in "biu" else hv
    if hv.dtype.kind != "f" or hv.shape not in ((), (1,)):
        raise MaterialError(f"h must be a scalar, got shape {hv.shape}" if hv.dtype.kind == "f"
                            else f"h must be a number, got dtype {hv.dtype}")
    out.append(hv.reshape(()))
    _check_values(*out)
    return _to_device(*out)


@functools.cache
def _identity():
    return jax.jit(lambda *xs: xs)


def _to_device(*arrays) -> tuple:
    """Small host arrays on the default device, through a jitted identity: its C++ dispatch costs
    a tenth of `jax.device_put`'s Python path for a few scalars (0.03 against 0.25 ms here),
    which a fit pays for its answer's `Material`."""
    return tuple(_identity()(*arrays))


def _check_values(ra, rd, rs, h) -> None:
    """`Material`'s value checks on host arrays: coefficients finite and >= 0, h finite and >= 1."""
    for name, v in (("ra", ra), ("rd", rd), ("rs", rs)):
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise MaterialError(f"{name} must be finite and >= 0, got {v.tolist()}")
    hv = float(h)
    if not np.isfinite(hv) or hv < 1:
        raise MaterialError(f"h must be finite and >= 1, got {hv}")


class Scene(eqx.Module):
    """What a render needs besides the material: mesh, camera, lights and ambient intensity `Ia`.

    `ambient` is a scalar (white) or RGB, stored as `(3,)`.
    """

    mesh: Mesh
    camera: Camera
    lights: PointLights
    ambient: Float[Array, "3"]

    def __init__(self, mesh: Mesh, camera: Camera, lights: PointLights, ambient: ArrayLike = 0.0):
        for name, value, cls in (("mesh", mesh, Mesh), ("camera", camera, Camera), ("lights", lights, PointLights)):
            if not isinstance(value, cls):
                raise DiffPhongError(f"Scene {name} must be a diffphong.{cls.__name__}, got {type(value).__name__}")
        self.mesh, self.camera, self.lights = mesh, camera, lights
        self.ambient = _rgb(ambient, "ambient", LightError)
        if _concrete(self.ambient):
            a = np.asarray(self.ambient)
            if not np.all(np.isfinite(a)) or np.any(a < 0):
                raise LightError(f"ambient must be finite and >= 0, got {a.tolist()}")
