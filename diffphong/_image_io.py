"""Reading and writing images with OpenImageIO; linear floats in memory, sRGB only in integer files.

Conventions: images are `(H, W, 3)` arrays, row 0 at the top, holding LINEAR values. Integer-coded
files (PNG, JPEG, 8/16-bit TIFF) store sRGB-encoded code values and are converted at this boundary;
float files (EXR, HDR, float TIFF) store linear values and are passed through unchanged.
"""

import contextlib
import os
import pathlib
import threading
from typing import NamedTuple

import numpy as np
import OpenImageIO as oiio
from jaxtyping import Bool, Float

from ._atomic import atomic_write
from ._constants import MAX_PIXELS
from ._errors import ImageError

# Refuse before allocating: a corrupt or hostile header can claim any size.
# Deflate never compresses better than 1032:1, so a PNG holds at most this many bytes of pixels per
# byte of file; a header that claims more is corrupt (OpenImageIO makes this check for EXR itself).
_PNG_MAX_RATIO = 1100

# Extension -> the valid `bits` for writing, the default first.
_WRITE_BITS = {
    ".exr": (32, 16),
    ".hdr": (32,),
    ".tif": (32, 8, 16),
    ".tiff": (32, 8, 16),
    ".png": (8, 16),
    ".jpg": (8,),
    ".jpeg": (8,),
}
_SUPPORTED = ", ".join(_WRITE_BITS)
_LDR = (".png", ".jpg", ".jpeg")
# By name: the binding's BASETYPE aliases (UINT8 / UCHAR) do not compare equal.
_INTEGER_TYPES = {"uint8": np.uint8, "int8": np.uint8, "uint16": np.uint16, "int16": np.uint16,
                  "uint32": np.uint32, "int32": np.uint32}


def srgb_to_linear(x) -> np.ndarray:
    """Decode sRGB values to linear with the IEC 61966-2-1 curve.

    `x / 12.92` for `x <= 0.04045`, else `((x + 0.055) / 1.055) ** 2.4`. Elementwise on any shape;
    float inputs keep their dtype, others become float64.
    """
    x = _as_float(x)
    power = ((np.maximum(x, 0.04045) + 0.055) / 1.055) ** 2.4
    return np.where(x <= 0.04045, x / 12.92, power).astype(x.dtype, copy=False)


def linear_to_srgb(x) -> np.ndarray:
    """Encode linear values to sRGB with the IEC 61966-2-1 curve.

    `12.92 x` for `x <= 0.0031308`, else `1.055 x ** (1 / 2.4) - 0.055`. Elementwise on any shape;
    float inputs keep their dtype, others become float64. No clipping.
    """
    x = _as_float(x)
    power = 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055
    return np.where(x <= 0.0031308, 12.92 * x, power).astype(x.dtype, copy=False)


def _as_float(x) -> np.ndarray:
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


class ImageData(NamedTuple):
    """An image read from a file, with what the fitter needs to know about its encoding.

    - `image`: `(H, W, 3)` float32, linear (see `read_image`).
    - `saturated`: `(H, W)` bool, true where any colour channel holds the top code value (255 or
      65535) of an integer-coded file; all false for float files.
    - `format`: OpenImageIO's format name: `"png"`, `"jpeg"`, `"tiff"`, `"openexr"` or `"hdr"`.
    - `bits`: bits per stored channel: 8, 16 (16-bit integers or half floats), 32 or 64.
    - `ldr`: true for integer-coded files (which were sRGB-decoded).
    - `alpha`: true if the file had an alpha channel (2 or 4 channels), which was dropped.
    """

    image: Float[np.ndarray, "H W 3"]
    saturated: Bool[np.ndarray, "H W"]
    format: str
    bits: int
    ldr: bool
    alpha: bool


def read_image(path: str | os.PathLike) -> Float[np.ndarray, "H W 3"]:
    """Read an image file as a `(H, W, 3)` float32 array of linear values, row 0 at the top.

    Float files (EXR, HDR, float TIFF) are returned as stored. Integer-coded files (8/16-bit PNG,
    JPEG, 8/16-bit TIFF) are taken to be sRGB-encoded, whatever their metadata says, and decoded to
    linear. Channels: 1 (gray) is replicated to RGB; 2 (gray + alpha) gives the gray replicated;
    3 is RGB; 4 (RGBA) gives RGB; alpha is dropped, with the colour as stored in the file (not
    multiplied by alpha). More channels are refused.

    **Raises:** `ImageError` for a missing file, a folder, an unsupported extension, an empty,
    unreadable, truncated or corrupt file, a header claiming more than `MAX_PIXELS` pixels, or more
    than 4 channels.
    """
    return read_image_info(path).image


def read_image_info(path: str | os.PathLike) -> ImageData:
    """Read an image file as `read_image` does, with its saturation mask and encoding (`ImageData`)."""
    path = pathlib.Path(path)
    check_extension(path)
    if not path.exists():
        raise ImageError(f"cannot read image {path}: no such file")
    if path.is_dir():
        raise ImageError(f"cannot read image {path}: it is a folder, not a file")
    if path.stat().st_size == 0:
        raise ImageError(f"cannot read image {path}: the file is empty (0 bytes)")
    # The whole dialogue with OpenImageIO, spec to close: libpng may print at any of its steps.
    with _c_stderr_silenced():
        pixels, fmt, (height, width, nchannels), nbytes, code_dtype = _read_pixels(path)
    ldr = code_dtype is not None
    pixels = np.asarray(pixels)
    if pixels.shape != (height, width, nchannels):
        raise ImageError(
            f"cannot read image {path}: got pixel data of shape {pixels.shape}, "
            f"expected {(height, width, nchannels)}"
        )
    colour = pixels[..., :1] if nchannels <= 2 else pixels[..., :3]
    if ldr:
        top = np.iinfo(code_dtype).max
        saturated = np.any(colour == top, axis=-1)
        linear = srgb_to_linear(colour.astype(np.float64) / top).astype(np.float32)
    else:
        saturated = np.zeros((height, width), dtype=bool)
        linear = colour.astype(np.float32, copy=False)
    image = np.ascontiguousarray(np.broadcast_to(linear, (height, width, 3)))
    return ImageData(image, saturated, fmt, 8 * nbytes, bool(ldr), nchannels in (2, 4))


def _read_pixels(path: pathlib.Path):
    """The stored pixels of `path` and what `read_image_info` needs of its spec."""
    config = oiio.ImageSpec()
    # Keep PNG's unassociated colour as stored instead of letting OIIO multiply it by alpha.
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        raise ImageError(f"cannot read image {path}: {_oiio_message(oiio.geterror())}")
    try:
        spec = inp.spec()
        fmt = inp.format_name()
        width, height, nchannels = spec.width, spec.height, spec.nchannels
        if width <= 0 or height <= 0 or spec.depth != 1:
            size = f"{width}x{height}x{spec.depth}"
            raise ImageError(f"cannot read image {path}: invalid size {size}")
        if width * height > MAX_PIXELS:
            raise ImageError(
                f"cannot read image {path}: header claims {width}x{height} pixels, more than the "
                f"limit of {MAX_PIXELS} pixels (corrupt or too large)"
            )
        if not 1 <= nchannels <= 4:
            raise ImageError(
                f"cannot read image {path}: {nchannels} channels {spec.channelnames}; "
                "expected 1 (gray), 2 (gray + alpha), 3 (RGB) or 4 (RGBA)"
            )
        nbytes = spec.format.size()
        file_size = path.stat().st_size
        if fmt == "png" and width * height * nchannels * nbytes > _PNG_MAX_RATIO * file_size:
            raise ImageError(
                f"cannot read image {path}: header claims {width}x{height} pixels, more than a PNG "
                f"file of {file_size} bytes can hold (truncated or corrupt)"
            )
        code_dtype = _INTEGER_TYPES.get(str(spec.format))
        read_as = "float" if code_dtype is None else np.dtype(code_dtype).name
        try:
            pixels = inp.read_image(format=read_as)
        except Exception as e:  # the binding raises for some conversions instead of returning None
            raise ImageError(f"cannot read image {path}: {e}") from None
        # Truncated files can come back as None or, for JPEG, as data with an error set: check both.
        if pixels is None or inp.has_error:
            raise ImageError(f"cannot read image {path}: {_oiio_message(inp.geterror())}")
    finally:
        inp.close()
    return pixels, fmt, (height, width, nchannels), nbytes, code_dtype


def write_image(
    path: str | os.PathLike,
    image: Float[np.ndarray, "H W 3"] | Float[np.ndarray, "H W"] | Float[np.ndarray, "H W 1"],
    *,
    bits: int | None = None,
    quality: int | None = None,
) -> pathlib.Path:
    """Write a linear image to `path`, the format chosen by the extension; return `path` as a `Path`.

    **Arguments:**
    - `path`: ends in `.exr` (float32, or half with `bits=16`), `.hdr` (RGBE: about 1% precision
      relative to a pixel's largest channel; negative values become 0), `.tif`/`.tiff` (float32, or
      sRGB-encoded integers with `bits=8` or `16`), `.png` (sRGB, 8-bit, or `bits=16`) or
      `.jpg`/`.jpeg` (sRGB, 8-bit, 4:4:4 chroma, quality 95 unless `quality` says otherwise).
    - `image`: `(H, W, 3)` RGB, or `(H, W)` / `(H, W, 1)` gray (written as RGB), linear values in any
      float dtype (numpy or JAX). Integer-coded outputs are clipped to [0, 1], sRGB-encoded and
      rounded to the nearest code value; float outputs keep values as they are.
    - `bits`: bits per channel; `None` for the format's default.
    - `quality`: JPEG quality, an integer from 1 (smallest file) to 100; `None` for 95. JPEG only.

    The file is written to a hidden temporary in the same folder, fsynced and renamed over `path`,
    so a failed write leaves any existing file untouched.

    **Raises:** `ImageError` for an unsupported extension, `bits` invalid for the format, `quality`
    not an integer in 1..100 or given for a format other than JPEG, a missing
    output folder, an array that is not float, empty, or of the wrong shape, or NaN/Inf values for
    an integer-coded format or HDR.
    """
    path = pathlib.Path(path)
    ext = check_extension(path)
    valid_bits = _WRITE_BITS[ext]
    if bits is None:
        bits = valid_bits[0]
    elif bits not in valid_bits:
        raise ImageError(
            f"cannot write {path}: bits={bits!r} is not valid for {ext}; "
            f"valid: {', '.join(map(str, valid_bits))}"
        )
    jpeg = ext in (".jpg", ".jpeg")
    if quality is not None:
        if not jpeg:
            raise ImageError(f"cannot write {path}: quality={quality!r} applies to JPEG files only (.jpg, .jpeg)")
        if isinstance(quality, bool) or not isinstance(quality, (int, np.integer)) or not 1 <= quality <= 100:
            raise ImageError(f"cannot write {path}: quality must be an integer from 1 to 100, got {quality!r}")
    if not path.parent.is_dir():
        raise ImageError(f"cannot write {path}: folder {path.parent} does not exist")
    if path.is_dir():
        raise ImageError(f"cannot write {path}: it is a folder")
    rgb = _as_rgb(path, image)
    integer = ext in _LDR or (ext in (".tif", ".tiff") and bits != 32)
    if (integer or ext == ".hdr") and not np.all(np.isfinite(rgb)):
        raise ImageError(
            f"cannot write {path}: the image has NaN or Inf values, which {ext} cannot store"
        )
    if integer:
        code_dtype = np.uint8 if bits == 8 else np.uint16
        top = np.iinfo(code_dtype).max
        codes = np.rint(linear_to_srgb(np.clip(rgb.astype(np.float64), 0.0, 1.0)) * top)
        pixels, typedesc = codes.astype(code_dtype), np.dtype(code_dtype).name
    else:
        pixels = rgb.astype(np.float32)
        typedesc = "half" if bits == 16 else "float"
    height, width, _ = pixels.shape
    spec = oiio.ImageSpec(width, height, 3, typedesc)
    if jpeg:
        spec.attribute("Compression", f"jpeg:{95 if quality is None else int(quality)}")
        # No chroma subsampling: it smears colour across the sharp silhouettes of renders.
        spec.attribute("jpeg:subsampling", "4:4:4")
    with atomic_write(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise ImageError(f"cannot write {path}: {_oiio_message(oiio.geterror())}")
        try:
            if not out.open(str(tmp), spec):
                raise ImageError(f"cannot write {path}: {_oiio_message(out.geterror())}")
            if not out.write_image(np.ascontiguousarray(pixels)):
                raise ImageError(f"cannot write {path}: {_oiio_message(out.geterror())}")
        finally:
            out.close()
    return path


def _as_rgb(path: pathlib.Path, image) -> np.ndarray:
    try:
        arr = np.asarray(image)
    except Exception as e:
        raise ImageError(
            f"cannot write {path}: cannot convert {type(image).__name__} to an array: {e}"
        ) from None
    # ml_dtypes floats (bfloat16 ...) from JAX are not np.floating subtypes.
    if not (np.issubdtype(arr.dtype, np.floating) or "float" in arr.dtype.name):
        raise ImageError(
            f"cannot write {path}: expected a float array of linear values, got dtype {arr.dtype}"
        )
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[-1] not in (1, 3):
        raise ImageError(
            f"cannot write {path}: expected an image of shape (H, W, 3), (H, W) or (H, W, 1), "
            f"got {np.shape(image)}"
        )
    if arr.size == 0:
        raise ImageError(f"cannot write {path}: the image is empty, shape {np.shape(image)}")
    dtype = np.float64 if arr.dtype.itemsize > 4 else np.float32
    return np.broadcast_to(arr, arr.shape[:2] + (3,)).astype(dtype)


def check_extension(path: pathlib.Path) -> str:
    ext = path.suffix.lower()
    if ext not in _WRITE_BITS:
        raise ImageError(
            f"unsupported image format for {path}: extension {path.suffix or '(none)'!r}; "
            f"supported: {_SUPPORTED}"
        )
    return ext


_stderr_lock = threading.Lock()
_stderr_users = 0
_stderr_saved: int | None = None


@contextlib.contextmanager
def _c_stderr_silenced():
    """Point file descriptor 2 at the null device while OpenImageIO reads.

    libpng prints each error to the C stderr besides handing it to OpenImageIO, which would add a
    second line to the command line's one-line error; the message is in the `ImageError` anyway.
    Counted, so that overlapping reads in several threads restore the real stderr only once.
    """
    global _stderr_users, _stderr_saved
    with _stderr_lock:
        if _stderr_users == 0:
            _stderr_saved = _redirect_stderr_to_null()
        _stderr_users += 1
    try:
        yield
    finally:
        with _stderr_lock:
            _stderr_users -= 1
            if _stderr_users == 0 and _stderr_saved is not None:
                os.dup2(_stderr_saved, 2)
                os.close(_stderr_saved)
                _stderr_saved = None


def _redirect_stderr_to_null() -> int | None:
    """Point descriptor 2 at the null device; return a duplicate of the old one (None if impossible)."""
    try:
        saved = os.dup(2)
    except OSError:
        return None
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 2)
        finally:
            os.close(null)
    except OSError:
        os.close(saved)
        return None
    return saved


def _oiio_message(message: str) -> str:
    message = " ".join(message.split())
    return message or "unreadable or corrupt image file"
