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

**JPEG** is more than rounding: each 8x8 block's DCT coefficients (of Y, Cb, Cr) are rounded to
multiples of the file's quantisation table `Q`, which the file holds (its DQT segments, read
here). A coefficient `c` with `|c| < Q/2` becomes 0 (an error of exactly `-c`); a larger one
errs by up to `Q/2` (variance `Q^2/12`). Given the model's image (which, where the model is
right, has the target's coefficients), `compression_variance` is the expected squared error per
pixel: the block's mean over its 64 coefficients (the DCT is orthonormal) of `c^2` where
`|c| < Q/2`, else `Q^2/12`, plus three roundings of 1/12 a component (the colour conversion,
the encoder's integer DCT and the decoder's inverse), taken through the YCbCr -> RGB transform
and the sRGB decode's slope. On a matte render it is 1.1-1.5 times the error libjpeg leaves
(quality 50-95: `tests/test_fit.py::test_encodings_are_read_from_the_data`). Chroma subsampled 2x (4:2:0, 4:2:2) is treated on
its subsampled grid; the upsampling's own error is not modelled. The verdict adds it to the
floor, so a misfit must exceed what the compression removed (about a code value) to be
called: a JPEG keeps no finer detail.
"""

import struct

from dataclasses import dataclass

import numpy as np

import diffphong as dp

_SAMPLE = 4096  # values checked first: data on no lattice is rejected after a few of them


@dataclass(frozen=True)
class Encoding:
    """A target's storage: `kind` one of `"float64"`, `"float32"`, `"half"`, `"rgbe"`,
    `"srgb8"`, `"srgb16"`; `jpeg`: for a JPEG file, its components' quantisation tables and
    sampling factors, `((Q (64,) natural order, h, v), ...)` (Y, Cb, Cr), else `None`."""

    kind: str
    jpeg: tuple | None = None

    def compression_variance(self, image: np.ndarray) -> np.ndarray | None:
        """The expected squared JPEG error `(H, W, 3)` (linear units squared) at the model's
        linear `image` `(H, W, 3)` (the module's docstring), or `None` for a lossless storage."""
        if self.jpeg is None:
            return None
        return _compression_variance(image, [(np.asarray(q, np.float64).reshape(8, 8), h, v) for q, h, v in self.jpeg])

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


def of_file(info, path) -> Encoding:
    """The encoding of the file `path`, read by `diffphong.read_image_info` as `info`."""
    if info.ldr:
        tables = jpeg_tables(path) if info.format in ("jpeg", "jpg") else None
        return Encoding("srgb8" if info.bits == 8 else "srgb16", tables)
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
        out.append(("half", lambda x: _exact_in(x, np.float16)))
    if np.finfo(dtype).bits > 32:
        out.append(("float32", lambda x: _exact_in(x, np.float32)))
    return out


def _exact_in(x: np.ndarray, dtype) -> bool:
    """Whether every value of `x` is one of `dtype`'s; a value past its range is not (its cast's
    overflow to inf is the answer, not a warning for the user)."""
    with np.errstate(over="ignore"):
        return bool(np.all(x.astype(dtype) == x))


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


# The JPEG file's quantisation, and the error it leaves (the module's docstring).

_ZIGZAG = np.array([0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20, 13, 6,
                    7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59, 52, 45, 38, 31,
                    39, 46, 53, 60, 61, 54, 47, 55, 62, 63])

def jpeg_tables(path) -> tuple | None:
    """The quantisation tables and sampling factors of a baseline or progressive JPEG file's
    components, `((Q (64,) natural order, h, v), ...)`, or `None` where the file has none."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:2] != b"\xff\xd8":
        return None
    tables, comps, i = {}, None, 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker, length = data[i + 1], struct.unpack(">H", data[i + 2:i + 4])[0]
        seg = data[i + 4:i + 2 + length]
        if marker == 0xDB:
            j = 0
            while j < len(seg):
                precision, slot = seg[j] >> 4, seg[j] & 15
                n = 128 if precision else 64
                values = np.frombuffer(seg[j + 1:j + 1 + n], ">u2" if precision else "u1").astype(float)
                natural = np.zeros(64)
                natural[_ZIGZAG] = values
                tables[slot] = natural.reshape(8, 8)
                j += 1 + n
        elif marker in (0xC0, 0xC1, 0xC2):  # frame: components' sampling factors and tables
            nc = seg[5]
            comps = [(seg[6 + 3 * c + 1] >> 4, seg[6 + 3 * c + 1] & 15, seg[6 + 3 * c + 2]) for c in range(nc)]
        elif marker == 0xDA:
            break
        i += 2 + length
    if comps is None or any(c[2] not in tables for c in comps):
        return None
    return tuple((tuple(tables[c[2]].reshape(-1)), c[0], c[1]) for c in comps)

def _dct_matrix() -> np.ndarray:
    """The orthonormal 8-point DCT-II matrix."""
    k = np.arange(8)
    m = np.cos(np.pi * (2 * k[None, :] + 1) * k[:, None] / 16) * np.sqrt(2 / 8)
    m[0] /= np.sqrt(2)
    return m

_DCT = _dct_matrix()

def _block_variance(plane: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The expected squared error (code values squared) at each pixel of `plane` `(h, w)` from
    rounding its 8x8 blocks' DCT coefficients to multiples of `q` `(8, 8)`: per block, uniform."""
    h, w = plane.shape
    H, W = -(-h // 8) * 8, -(-w // 8) * 8
    p = np.pad(plane, ((0, H - h), (0, W - w)), mode="edge")
    blocks = p.reshape(H // 8, 8, W // 8, 8).transpose(0, 2, 1, 3)
    c = np.einsum("ij,abjk,lk->abil", _DCT, blocks - 128, _DCT)
    err = np.where(np.abs(c) < q / 2, c * c, q * q / 12)
    v = err.sum(axis=(2, 3)) / 64
    return np.repeat(np.repeat(v, 8, 0), 8, 1)[:h, :w]

def _compression_variance(image: np.ndarray, tables: list) -> np.ndarray:
    """`Encoding.compression_variance` with the tables as `(8, 8)` arrays."""
    codes = dp.linear_to_srgb(np.clip(np.asarray(image, float), 0, 1)) * 255
    r, g, b = codes[..., 0], codes[..., 1], codes[..., 2]
    ycc = [0.299 * r + 0.587 * g + 0.114 * b,
           -0.168736 * r - 0.331264 * g + 0.5 * b + 128,
           0.5 * r - 0.418688 * g - 0.081312 * b + 128]
    hmax, vmax = max(t[1] for t in tables), max(t[2] for t in tables)
    var = []
    for plane, (q, hs, vs) in zip(ycc, tables):
        fy, fx = vmax // vs, hmax // hs
        if fy > 1 or fx > 1:
            h, w = plane.shape
            Hh, Ww = -(-h // fy) * fy, -(-w // fx) * fx
            pp = np.pad(plane, ((0, Hh - h), (0, Ww - w)), mode="edge").reshape(Hh // fy, fy, Ww // fx, fx).mean((1, 3))
            v = _block_variance(pp, q)
            v = np.repeat(np.repeat(v, fy, 0), fx, 1)[:h, :w]  # the upsampling's own error is not modelled
        else:
            v = _block_variance(plane, q)
        var.append(v + 3 / 12)  # rounding in the colour conversion and in the (integer) DCT and inverse DCT
    vy, vcb, vcr = var
    rgb = np.stack([vy + 1.402**2 * vcr, vy + 0.344136**2 * vcb + 0.714136**2 * vcr, vy + 1.772**2 * vcb], -1)
    slope = (dp.srgb_to_linear(np.clip((codes + 0.5) / 255, 0, 1)) - dp.srgb_to_linear(np.clip((codes - 0.5) / 255, 0, 1)))
    return rgb * slope**2
