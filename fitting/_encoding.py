"""How a target was stored, and the rounding step its storage left at each value.

A target that went through a file (or any coarser number format than its array's dtype) is
known only to within half its format's step at each value: an 8-bit sRGB code is 1/255 of the
encoded range, whose linear size grows with the value; a half float keeps 11 significant bits,
a float32 24; RGBE (`.hdr`) keeps 8 bits of mantissa per channel, scaled by the exponent of
the pixel's largest channel. Rounding to the nearest step leaves an error spread uniformly over
`[-q/2, q/2]`: a variance of `q^2 / 12`, which the verdict (`fitting._verdict`) takes as a
floor of the noise.

The encoding is read from the file where there is one (`diffphong.read_image_info`), from the
dtype of an integer or half/float32 array, and otherwise detected from the data: the values of
a float64 array that all lie on the lattice of a coarser format were stored in it (an 8-bit
PNG decoded by another library, a float32 render cast to float64). Formats are tried from the
coarsest (8-bit sRGB) to the finest (float32); float64 data on no lattice is its own precision.
"""

from dataclasses import dataclass

import numpy as np

import diffphong as dp

_SAMPLE = 4096  # values checked first: data on no lattice is rejected after a few of them


@dataclass(frozen=True)
class Encoding:
    """A target's storage: `kind` one of `"float64"`, `"float32"`, `"half"`, `"rgbe"`,
    `"srgb8"`, `"srgb16"`; `lossy` for a JPEG file (its compression error is more than rounding)."""

    kind: str
    lossy: bool = False

    def step(self, values: np.ndarray) -> np.ndarray | None:
        """The rounding step `q` at each of `values` `(..., 3)` (linear), or `None` for float64.

        For RGBE the step is that of the pixel's largest channel, so `values` must hold whole
        pixels on its last axis.
        """
        x = np.abs(np.asarray(values, np.float64))
        if self.kind == "float64":
            return None
        if self.kind == "float32":
            return np.spacing(x.astype(np.float32)).astype(np.float64)
        if self.kind == "half":
            return np.spacing(np.minimum(x, 65504.0).astype(np.float16)).astype(np.float64)
        if self.kind == "rgbe":
            exponent = np.frexp(np.max(x, axis=-1, keepdims=True))[1]
            return np.broadcast_to(np.ldexp(1.0, exponent - 8), x.shape).copy()
        top = 255.0 if self.kind == "srgb8" else 65535.0
        code = np.rint(dp.linear_to_srgb(np.clip(x, 0.0, 1.0)) * top)
        lo = dp.srgb_to_linear(np.clip(code - 0.5, 0.0, top) / top)
        hi = dp.srgb_to_linear(np.clip(code + 0.5, 0.0, top) / top)
        return np.asarray(hi - lo, np.float64)


FLOAT64 = Encoding("float64")


def of_file(info) -> Encoding:
    """The encoding of a file read by `diffphong.read_image_info`."""
    lossy = info.format in ("jpeg", "jpg")
    if info.ldr:
        return Encoding("srgb8" if info.bits == 8 else "srgb16", lossy)
    if info.format == "hdr":
        return Encoding("rgbe")
    if info.bits == 16:
        return Encoding("half")
    return detect(np.asarray(info.image)) if info.bits == 32 else FLOAT64


def of_array(a: np.ndarray) -> Encoding:
    """The encoding of an array target: integer arrays are sRGB codes; floats are detected from the data."""
    if np.issubdtype(a.dtype, np.integer):
        return Encoding("srgb8" if np.iinfo(a.dtype).max <= 255 else "srgb16")
    return detect(a)


def _on_srgb_lattice(x: np.ndarray, top: float, tol: float) -> bool:
    if np.any(x < 0) or np.any(x > 1):
        return False
    code = dp.linear_to_srgb(x) * top
    return bool(np.max(np.abs(code - np.rint(code))) < tol)


def _on_rgbe_lattice(x: np.ndarray) -> bool:
    if x.ndim != 2 or x.shape[-1] != 3 or np.any(x < 0):
        return False
    big = np.max(x, axis=-1, keepdims=True)
    x, big = x[big[:, 0] > 0], big[big[:, 0] > 0]
    if x.size == 0:
        return False
    mantissa = x * np.ldexp(1.0, 8 - np.frexp(big)[1])
    frac = mantissa - np.floor(mantissa)
    return bool(np.max(np.abs(frac - frac.flat[0])) < 1e-3)  # decoders add 0 or 1/2 of a step


def _lattices(dtype) -> list:
    """`(kind, test)` from the coarsest format to the finest that is coarser than `dtype`."""
    out = [("srgb8", lambda x: _on_srgb_lattice(x, 255.0, 2e-3)),
           ("srgb16", lambda x: _on_srgb_lattice(x, 65535.0, 2e-2)),
           ("rgbe", _on_rgbe_lattice)]
    if np.finfo(dtype).bits > 16:
        out.append(("half", lambda x: bool(np.all(x.astype(np.float16) == x))))
    if np.finfo(dtype).bits > 32:
        out.append(("float32", lambda x: bool(np.all(x.astype(np.float32) == x))))
    return out


def detect(a: np.ndarray) -> Encoding:
    """The coarsest format whose lattice holds every finite value of the float image `a` `(H, W, 3)`."""
    a = np.asarray(a)
    if a.dtype == np.float16:
        return Encoding("half")
    fallback = Encoding("float32") if a.dtype == np.float32 else FLOAT64
    pixels = a.reshape(-1, a.shape[-1]) if a.ndim >= 2 else a.reshape(-1, 1)
    pixels = pixels[np.all(np.isfinite(pixels), axis=-1)]
    if pixels.size == 0:
        return fallback
    sample = pixels[:: max(pixels.shape[0] // _SAMPLE, 1)]
    for kind, test in _lattices(a.dtype):
        if test(sample) and test(pixels):
            return Encoding(kind)
    return fallback
