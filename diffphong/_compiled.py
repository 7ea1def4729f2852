"""The Python side of the C++ z-buffer (`_zbuffer.cc`): loading, registration, the FFI call.

The extension is an ordinary CPython module whose `zbuffer` attribute is the XLA FFI handler
as a `PyCapsule`: the import system finds it wherever pip put it (wheel, editable install,
in-place build), a missing build is a plain `ImportError`, and no binding library is needed.
It is registered with XLA on first use, not on import.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from ._errors import OptionError

TARGET = "diffphong_zbuffer"
CANVAS_TARGET = "diffphong_zbuffer_canvas"
DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


@functools.cache
def _load():
    """`(module, None)` if the extension imports, else `(None, the ImportError's text)`."""
    try:
        from . import _zbuffer
    except ImportError as e:
        return None, str(e)
    return _zbuffer, None


def available() -> bool:
    """Whether the compiled z-buffer was built and imports."""
    return _load()[0] is not None


def missing_message() -> str:
    """Why the kernel is unavailable and how to get it."""
    reason = _load()[1]
    return (
        "diffphong's compiled z-buffer (diffphong._zbuffer) is not built"
        + (f" ({reason})" if reason else "")
        + ": reinstall diffphong with a C++17 compiler on PATH (`pip install .`, or "
        "`python setup.py build_ext --inplace` in a checkout)"
    )


@functools.cache
def _register() -> None:
    module, _ = _load()
    if module is None:
        raise OptionError(missing_message())
    jax.ffi.register_ffi_target(TARGET, module.zbuffer, platform="cpu")
    jax.ffi.register_ffi_target(CANVAS_TARGET, module.zbuffer_canvas, platform="cpu")


def _operands(x, y, w, near) -> tuple:
    """The kernel's coordinate operands in one float dtype, without gradients (the kernel registered)."""
    dtype = jnp.result_type(x, y, w)
    if dtype not in DTYPES:
        raise OptionError(f"the compiled z-buffer supports float32 and float64 coordinates, got {dtype}")
    _register()
    x, y, w = (jax.lax.stop_gradient(jnp.asarray(a, dtype)) for a in (x, y, w))
    # near is an array leaf of the camera, so it is an operand, not an attribute: new values
    # then reuse the compiled program, and vmap over cameras works.
    return x, y, w, jax.lax.stop_gradient(jnp.asarray(near).astype(dtype))


def face_ids(
    x: Float[Array, "V"],
    y: Float[Array, "V"],
    w: Float[Array, "V"],
    faces: Int[Array, "F 3"],
    near: Float[Array, ""],
    *,
    width: int,
    height: int,
    perspective: bool,
    cull_backfaces: bool,
    threads: int = 0,
) -> Int[Array, "H W"]:
    """The visible face at each pixel centre, by the C++ kernel (CPU only).

    Same rules as the JAX path of `rasterize`: top-left fill rule, faces with a vertex at
    `w <= near` culled, zero-area and non-finite faces drawn nowhere, nearest depth wins and
    ties go to the smaller face id.

    **Arguments:**

    - `x`, `y`, `w`: per-vertex pixel coordinates and depth (`Camera.to_pixels`), float32
      or float64; no gradient flows through them.
    - `faces`: `(F, 3)` vertex indices.
    - `near`: the near-plane distance.
    - `width`, `height`: the image size (static).
    - `perspective`: depth is `1 / sum(lam / w)` if true, else `sum(lam * w)`.
    - `cull_backfaces`: keep only faces with negative signed screen area.
    - `threads`: worker threads; 0 picks one per core. The result never depends on it.

    **Returns:** `(H, W)` int32 face ids, `-1` on the background.
    """
    x, y, w, near = _operands(x, y, w, near)
    call = jax.ffi.ffi_call(
        TARGET,
        jax.ShapeDtypeStruct((height, width), jnp.int32),
        # The kernel loops over leading axes that all inputs share; broadcasting the few
        # unbatched ones (faces, near) is cheap beside a frame.
        vmap_method="broadcast_all",
    )
    return call(
        x,
        y,
        w,
        jnp.asarray(faces, jnp.int32),
        near,
        perspective=bool(perspective),
        cull_backfaces=bool(cull_backfaces),
        threads=np.int32(threads),
    )


def canvas_face_ids(
    x: Float[Array, "V"],
    y: Float[Array, "V"],
    w: Float[Array, "V"],
    faces: Int[Array, "F 3"],
    near: Float[Array, ""],
    size: Int[Array, "2"],
    *,
    capacity: int,
    perspective: bool,
    cull_backfaces: bool,
    threads: int = 0,
) -> Int[Array, "N"]:
    """`face_ids` on a flat canvas: the image size comes as data, so one compiled program
    serves every image of up to `capacity` pixels.

    **Arguments:** as `face_ids`, with `size` `(2,)` int32 `(width, height)` (traced) in place of
    the static `width`, `height`, and `capacity` (static) the canvas's pixels; an image of more
    raises an error when the program runs.

    **Returns:** `(capacity,)` int32: pixel `(i, j)`'s face id at `i * width + j`, `-1` on the
    background and past the image's `width * height` pixels.
    """
    x, y, w, near = _operands(x, y, w, near)
    call = jax.ffi.ffi_call(CANVAS_TARGET, jax.ShapeDtypeStruct((capacity,), jnp.int32), vmap_method="broadcast_all")
    return call(x, y, w, jnp.asarray(faces, jnp.int32), near, jnp.asarray(size, jnp.int32),
                perspective=bool(perspective), cull_backfaces=bool(cull_backfaces), threads=np.int32(threads))
