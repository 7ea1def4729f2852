"""Visibility: which triangle covers each pixel centre, with its barycentrics and depth.

Two backends find the face ids with the same rules: a C++ kernel called through `jax.ffi`
(`_zbuffer.cc`, CPU only, built at install) and the pure-JAX path below, which runs anywhere.
Coverage (the edge functions and the top-left rule) is computed with the same arithmetic, so
both are watertight; depth is rounded differently (the kernel divides once per pixel, and XLA
fuses multiply-adds into FMAs), so they agree on every pixel except where rounding decides (a
pixel centre within an ulp of an edge, or two faces' depths within an ulp).

The JAX z-buffer is built by scattering, not by looping over triangles per pixel: every
triangle's pixel-centre bounding box is cut into `K x K` windows; the windows of all
triangles are enumerated from a prefix sum and processed in fixed-size chunks inside a
`lax.while_loop`, so shapes are static (jit-able) and the cost grows with the number of
windows, i.e. with covered area plus triangle count, never with pixels x triangles.
"""

import functools
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from . import _compiled
from ._camera import Camera
from ._errors import OptionError, check_option
from ._mesh import Mesh
from ._scene import Scene

BACKENDS = ("auto", "compiled", "jax")
_NO_FACE = jnp.iinfo(jnp.int32).max


class Fragments(eqx.Module):
    """Per-pixel output of `rasterize`, the input of `interpolate` and `shade`.

    **Attributes:**

    - `face_id`: `(H, W)` int32, index of the visible face, `-1` on the background.
    - `bary`: `(H, W, 3)` perspective-correct barycentrics of the pixel centre in that face
      (weights of its vertices 0, 1, 2); zero on the background.
    - `bary_screen`: `(H, W, 3)` the same in screen space (linear in pixel coordinates).
    - `depth`: `(H, W)` distance along the camera's forward axis; `inf` on the background.

    `bary`, `bary_screen` and `depth` are differentiable with respect to vertex positions
    and camera inside each face; `face_id` (visibility) carries no gradient.
    """

    face_id: Int[Array, "H W"]
    bary: Float[Array, "H W 3"]
    bary_screen: Float[Array, "H W 3"]
    depth: Float[Array, "H W"]

    @property
    def mask(self) -> Bool[Array, "H W"]:
        """Coverage: `True` where a face is visible."""
        return self.face_id >= 0


def _edge_setup(x, y):
    """Per face and edge, the canonical anchor and direction of the edge and its sign.

    Each edge's function is evaluated from its lexicographically smaller endpoint, so the
    two faces sharing an edge compute bitwise-opposite values: no pixel centre on a shared
    edge is dropped or drawn twice.
    """
    xn, yn = jnp.roll(x, -1, axis=1), jnp.roll(y, -1, axis=1)
    swap = (xn < x) | ((xn == x) & (yn < y))
    ax, ay = jnp.where(swap, xn, x), jnp.where(swap, yn, y)
    dx, dy = jnp.where(swap, x - xn, xn - x), jnp.where(swap, y - yn, yn - y)
    area2 = (x[:, 1] - x[:, 0]) * (y[:, 2] - y[:, 0]) - (x[:, 2] - x[:, 0]) * (y[:, 1] - y[:, 0])
    sigma = jnp.where(swap, -1.0, 1.0) * jnp.sign(area2)[:, None]
    # Top-left rule on the edge as traversed with the interior on its positive side.
    top_left = (sigma * dy > 0) | ((sigma * dy == 0) & (sigma * dx < 0))
    return jnp.stack([ax, ay, dx, dy, sigma], axis=-1), top_left, area2


def _face_boxes(x, y, w, camera: Camera, cull_backfaces: bool, size=None):
    edges, top_left, area2 = _edge_setup(x, y)
    valid = jnp.all(w > camera.near, axis=1) & (area2 != 0) & jnp.isfinite(area2)
    if cull_backfaces:
        valid &= area2 < 0  # counter-clockwise in y-up NDC is clockwise with rows going down
    width, height = (camera.width, camera.height) if size is None else size

    def pixel_range(lo, hi, n):
        first = jnp.ceil(jnp.clip(lo - 0.5, -1.0, n)).astype(jnp.int32)
        last = jnp.floor(jnp.clip(hi - 0.5, -1.0, n)).astype(jnp.int32)
        return jnp.maximum(first, 0), jnp.minimum(last, n - 1)

    j0, j1 = pixel_range(x.min(axis=1), x.max(axis=1), width)
    i0, i1 = pixel_range(y.min(axis=1), y.max(axis=1), height)
    return edges, top_left, valid, (i0, i1, j0, j1)


def _window_samples(scene: Scene, window: int, chunk: int, cull_backfaces: bool, canvas=None):
    """The sample generator shared by the z-buffer and the coverage count.

    `canvas`: `(size, capacity)` for a flat canvas (`canvas_face_ids`): the image's `(width,
    height)` (int32, may be traced) and the canvas's pixels (static); `None`: the camera's image.

    **Returns:** `(total, samples)`: the number of windows, and a function mapping the
    index of a chunk's first window to `(pix, depth, face, inside)`, each
    `(chunk * K * K,)`, with `pix = H * W` (the capacity, on a canvas) for samples outside
    the image or the face. `depth` has the dtype of `Camera.to_pixels`' widest output.
    """
    camera, faces = scene.camera, scene.mesh.faces
    size, num_pixels = (None, camera.width * camera.height) if canvas is None else canvas
    x, y, w = jax.tree.map(jax.lax.stop_gradient, camera.to_pixels(scene.mesh.vertices, _float_size(size, scene)))
    # Mixed inputs (a float32 eye, the default float64 up) give float64 x, y and float32 w:
    # one dtype for all three, so that the depth is the z-buffer's dtype (`_visibility`).
    dtype = jnp.result_type(x, y, w)
    x, y, w = x.astype(dtype), y.astype(dtype), w.astype(dtype)
    x, y, w = x[faces], y[faces], w[faces]
    edges, top_left, valid, (i0, i1, j0, j1) = _face_boxes(x, y, w, camera, cull_backfaces, size)
    k = window
    nx = jnp.where(j1 >= j0, (j1 - j0) // k + 1, 0)
    ny = jnp.where(i1 >= i0, (i1 - i0) // k + 1, 0)
    # Window indices run to the total over all faces, which passes 2^31 (2,200 full-screen faces
    # at 4096^2): int64 where x64 is on. Without it, a total that int32 cannot hold is an error.
    index = jax.dtypes.canonicalize_dtype(jnp.int64)
    count = jnp.where(valid, nx * ny, 0).astype(index)
    ends = jnp.cumsum(count)
    if index != jnp.int64:
        # Each count is below 2^31, so the first wrap leaves its end below its own count.
        wraps = jnp.any(ends < count) | (ends[-1] > jnp.iinfo(index).max - chunk)
        ends = eqx.error_if(
            ends, wraps, f"the JAX rasterizer's {window}x{window} pixel windows over all faces number 2^31 or"
            " more, past its int32 counts: enable jax_enable_x64, pass a larger window=, or use backend='compiled'")
    num_faces = faces.shape[0]
    width = camera.width if size is None else size[0]
    off_i, off_j = jnp.divmod(jnp.arange(k * k, dtype=jnp.int32), k)
    perspective = camera.projection == "perspective"

    def samples(start):
        idx = start + jnp.arange(chunk, dtype=ends.dtype)
        t = jnp.minimum(jnp.searchsorted(ends, idx, side="right"), num_faces - 1)
        local = (idx - (ends[t] - count[t])).astype(jnp.int32)  # below one face's count (+ chunk)
        wi, wj = jnp.divmod(local, jnp.maximum(nx[t], 1))
        pi = (i0[t] + wi * k)[:, None] + off_i[None]
        pj = (j0[t] + wj * k)[:, None] + off_j[None]
        live = (idx < ends[-1])[:, None] & (pi <= i1[t][:, None]) & (pj <= j1[t][:, None])
        px, py = pj.astype(x.dtype) + 0.5, pi.astype(x.dtype) + 0.5
        e = edges[t][:, None]  # (chunk, 1, 3, 5)
        val = e[..., 4] * (e[..., 2] * (py[..., None] - e[..., 1]) - e[..., 3] * (px[..., None] - e[..., 0]))
        inside = jnp.all((val > 0) | ((val == 0) & top_left[t][:, None]), axis=-1) & live
        # The barycentric weight of vertex k is the edge function of the opposite edge.
        lam = jnp.roll(val, -1, axis=-1)
        lam = lam / jnp.sum(lam, axis=-1, keepdims=True)
        wt = w[t][:, None]
        depth = 1 / jnp.sum(lam / wt, axis=-1) if perspective else jnp.sum(lam * wt, axis=-1)
        depth = jnp.where(inside, depth, jnp.inf).reshape(-1)
        pix = jnp.where(inside, pi * width + pj, num_pixels).reshape(-1)
        face = jnp.broadcast_to(t[:, None], inside.shape).reshape(-1).astype(jnp.int32)
        return pix, depth, face, inside.reshape(-1)

    return ends[-1], samples


def _float_size(size, scene: Scene):
    """A traced `(width, height)` as the vertices' float dtype (what `Camera.to_pixels` divides by), or `None`."""
    if size is None:
        return None
    dtype = jnp.result_type(scene.mesh.vertices.dtype, scene.camera.eye.dtype)
    return size[0].astype(dtype), size[1].astype(dtype)


def _visibility(scene: Scene, window: int, chunk: int, cull_backfaces: bool, canvas=None) -> Int[Array, "H W"]:
    """The z-buffer's face ids `(H, W)`, or `(capacity,)` on a canvas (`_window_samples`)."""
    camera = scene.camera
    total, samples = _window_samples(scene, window, chunk, cull_backfaces, canvas)

    def body(state):
        start, zbuf, fid = state
        pix, depth, face, _ = samples(start)
        znew = zbuf.at[pix].min(depth, mode="drop")
        # Compare with the very values just scattered, so the winner's id is found exactly.
        hit = depth == znew.at[pix].get(mode="fill", fill_value=-jnp.inf)
        cand = jnp.full_like(fid, _NO_FACE).at[pix].min(jnp.where(hit, face, _NO_FACE), mode="drop")
        fid = jnp.where(znew < zbuf, cand, jnp.minimum(fid, cand))
        return start + chunk, znew, fid

    num_pixels = camera.width * camera.height if canvas is None else canvas[1]
    # The buffer holds the samples' depths exactly: a narrower one rounds them on the
    # scatter, and `depth == znew` then finds no winner.
    dtype = jnp.result_type(*jax.eval_shape(camera.to_pixels, scene.mesh.vertices))
    zbuf = jnp.full((num_pixels,), jnp.inf, dtype)
    fid = jnp.full((num_pixels,), _NO_FACE, jnp.int32)
    init = (jnp.zeros((), total.dtype), zbuf, fid)
    _, _, fid = jax.lax.while_loop(lambda s: s[0] < total, body, init)
    fid = jnp.where(fid == _NO_FACE, -1, fid)
    return fid if canvas is not None else fid.reshape(camera.height, camera.width)


@eqx.filter_jit
def coverage_count(
    scene: Scene, *, window: int | None = None, cull_backfaces: bool = False
) -> Int[Array, "H W"]:
    """How many faces cover each pixel centre (a diagnostic for the fill rule)."""
    window = _default_window(scene) if window is None else window
    chunk = _chunk_size(scene, window)
    total, samples = _window_samples(scene, window, chunk, cull_backfaces)
    num_pixels = scene.camera.width * scene.camera.height

    def body(state):
        start, counts = state
        pix, _, _, inside = samples(start)
        return start + chunk, counts.at[pix].add(inside.astype(jnp.int32), mode="drop")

    init = (jnp.zeros((), total.dtype), jnp.zeros((num_pixels,), jnp.int32))
    _, counts = jax.lax.while_loop(lambda s: s[0] < total, body, init)
    return counts.reshape(scene.camera.height, scene.camera.width)


def _chunk_size(scene: Scene, window: int, pixels: int | None = None) -> int:
    # Windows per loop iteration: enough for a typical frame in one pass, bounded in memory.
    pixels = scene.camera.width * scene.camera.height if pixels is None else pixels
    want = max(scene.mesh.faces.shape[0], pixels // window**2, 1024)
    return int(min(1 << 16, 1 << (want - 1).bit_length()))


def _default_window(scene: Scene, pixels: int | None = None) -> int:
    # Meshes with many triangles per pixel have tiny triangles: small windows waste less.
    pixels = scene.camera.width * scene.camera.height if pixels is None else pixels
    return 2 if scene.mesh.faces.shape[0] * 8 > pixels else 4


def _visibility_compiled(scene: Scene, cull_backfaces: bool, threads: int = 0) -> Int[Array, "H W"]:
    camera = scene.camera
    x, y, w = camera.to_pixels(scene.mesh.vertices)
    return _compiled.face_ids(
        x,
        y,
        w,
        scene.mesh.faces,
        camera.near,
        width=camera.width,
        height=camera.height,
        perspective=camera.projection == "perspective",
        cull_backfaces=cull_backfaces,
        threads=threads,
    )


@functools.cache
def _warn_missing_kernel() -> None:
    warnings.warn(
        _compiled.missing_message() + "; rasterize(backend='auto') uses the slower pure-JAX path",
        RuntimeWarning,
        stacklevel=5,  # the caller of rasterize, through _either and _face_id
    )


def _face_id(scene: Scene, backend: str, window: int | None, cull_backfaces: bool) -> Int[Array, "H W"]:
    check_option("backend", backend, BACKENDS)
    window = _default_window(scene) if window is None else window

    def scatter(s):
        return _visibility(s, window, _chunk_size(s, window), cull_backfaces)

    def compiled(s):
        return _visibility_compiled(s, cull_backfaces)

    return _either(scene, backend, scatter, compiled)


def _either(scene: Scene, backend: str, scatter, compiled):
    """`compiled(scene)` (the C++ kernel) or `scatter(scene)` (the JAX path), as `backend` chooses (`rasterize`)."""
    if backend == "jax":
        return scatter(scene)
    dtype = jnp.result_type(scene.mesh.vertices.dtype, scene.camera.eye.dtype)
    if backend == "compiled":
        if not _compiled.available():
            raise OptionError(_compiled.missing_message() + "; or pass backend='jax'")
        return compiled(scene)
    if not _compiled.available():
        _warn_missing_kernel()
        return scatter(scene)
    if dtype not in _compiled.DTYPES:
        return scatter(scene)
    # Chosen where the computation is lowered, not where it is traced: GPU/TPU keep scatters.
    return jax.lax.platform_dependent(scene, cpu=compiled, default=scatter)


@eqx.filter_jit
def rasterize(
    scene: Scene,
    *,
    backend: str = "auto",
    window: int | None = None,
    cull_backfaces: bool = False,
) -> Fragments:
    """Find the nearest face at every pixel centre (an exact z-buffer).

    Pixel `(i, j)` is sampled at `(j + 0.5, i + 0.5)`; a sample exactly on an edge belongs to
    one face only (top-left rule), so closed meshes have no holes or double coverage.
    Faces with a vertex in front of the camera's near plane are culled whole (not
    clipped); zero-area faces cover nothing. Back faces are rasterised unless
    `cull_backfaces=True`. Nearest depth wins; equal depths go to the smaller face id.

    **Arguments:**

    - `scene`: the scene; only mesh and camera are used.
    - `backend`: how visibility is found (static). `"compiled"`: the C++ z-buffer, CPU
      only, float32/float64; raises `OptionError` where it was not built. `"jax"`: the
      pure-JAX scatter z-buffer, any platform and dtype. `"auto"` (default): the compiled
      kernel when the computation runs on CPU and the kernel is built (else the JAX path,
      with a warning once per process if the kernel is missing). Both give the same face
      ids up to rounding at edges and depth ties; the barycentrics and depth, and so all
      gradients, are computed in JAX either way.
    - `window`: size `K` of the `K x K` pixel windows triangles are cut into on the JAX
      path (static; default 2 for meshes with more than one face per 8 pixels, else 4).
    - `cull_backfaces`: drop faces whose screen projection is clockwise (facing away).

    **Returns:** `Fragments` with `(H, W)` face ids, barycentrics and depth.
    """
    return _fragments(scene, _face_id(scene, backend, window, cull_backfaces))


def pixel_centres(camera: Camera, dtype) -> tuple[Array, Array]:
    """`(x, y)` pixel-centre coordinates, each `(H, W)`: `x = j + 0.5`, `y = i + 0.5`."""
    y, x = jnp.meshgrid(
        jnp.arange(camera.height, dtype=dtype) + 0.5, jnp.arange(camera.width, dtype=dtype) + 0.5, indexing="ij"
    )
    return x, y


def _face_coefficients(camera: Camera, mesh: Mesh, size=None) -> tuple[Array, ...]:
    """Per face, the nine numbers that make its fragments cheap at any pixel centre.

    With `u = px - x0`, `v = py - y0` (pixel centre relative to vertex 0), the edge functions
    through vertex 0, divided by twice the signed area `A`, are the screen-space weights
    `lam2 = a0 v - b0 u` and `lam1 = a2 v - b2 u`, and `lam0 = 1 - lam1 - lam2` (the three
    edge functions sum to `A` everywhere). Anchoring at a vertex, not expanding to
    `a px + b py + c`, keeps the cancellation at the scale of the triangle, not of the image.

    **Returns:** `(x0, y0, a0, b0, a2, b2, k0, k1, k2)`, each `(F,)`: `k = 1 / w` per vertex
    for a perspective camera, `k = w` for an orthographic one. `size`: `Camera.to_pixels`'.
    """
    x, y, w = camera.to_pixels(mesh.vertices, size)
    # (3, F) rows: XLA's CPU gather is per element and fast only for 1-D index rows.
    x, y, w = (a.at[mesh.faces.T].get(mode="promise_in_bounds") for a in (x, y, w))
    area2 = (x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0])
    # Zero-area and culled faces are never visible: the guards only keep their NaNs out of
    # gradients that the background pixels (face 0 stands in for them) send back with weight 0.
    inv = 1 / jnp.where(area2 != 0, area2, 1)
    safe_w = jnp.where(w != 0, w, 1)
    k = 1 / safe_w if camera.projection == "perspective" else safe_w
    a0, b0 = (x[1] - x[0]) * inv, (y[1] - y[0]) * inv
    a2, b2 = (x[0] - x[2]) * inv, (y[0] - y[2]) * inv
    return x[0], y[0], a0, b0, a2, b2, k[0], k[1], k[2]


def _affine(coef: tuple[Array, ...], c0: Array, c1: Array, c2: Array) -> tuple[Array, Array, Array]:
    """`(A, B, C)` with `c0 lam0 + c1 lam1 + c2 lam2 = A + B u + C v` (`_face_coefficients`' `u`, `v`)."""
    a0, b0, a2, b2 = (t.reshape((1,) * (c0.ndim - 1) + t.shape) for t in coef[2:6])
    d1, d2 = c1 - c0, c2 - c0
    return c0, -b2 * d1 - b0 * d2, a2 * d1 + a0 * d2


def face_interpolant(
    camera: Camera,
    mesh: Mesh,
    corners: tuple[Float[Array, "C F"], Float[Array, "C F"], Float[Array, "C F"]],
    perspective: bool = True,
) -> tuple[Array, Array, Float[Array, "3 C F"], Float[Array, "3 F"] | None]:
    """Per face, attribute interpolation as a function of the pixel centre.

    With `(u, v)` the pixel centre relative to vertex 0 (`_face_coefficients`), screen-space
    interpolation `sum_k lam_k c_k` is affine: `c_0 + B u + C v`. Perspective-correct
    interpolation `sum_k lam_k k_k c_k / sum_k lam_k k_k` (`k_k = 1 / w_k`) is
    `c_0 + (B u + C v) / (k_0 + B' u + C' v)`, the numerator being
    `sum_k lam_k k_k (c_k - c_0)`: its rounding scales with the attribute's variation over
    the face, not with its size. Evaluating these needs one 1-D gather per coefficient and
    pixel, not the fragments' barycentrics, corner indices and corner attributes.

    **Arguments:** `corners`: the attribute values `(C, F)` at each face's vertices 0, 1, 2.
    `perspective`: perspective-correct (for a perspective camera) or screen-space.

    **Returns:** `(x0, y0, num, den)`: vertex 0's pixel coordinates `(F,)`, `(c_0, B, C)`
    per channel `(3, C, F)` and the denominator's `(k_0, B', C')`, `(3, F)` (`None`: affine).
    """
    coef = _face_coefficients(camera, mesh)
    x0, y0, k = coef[0], coef[1], coef[6:]
    c0, c1, c2 = corners
    if not (perspective and camera.projection == "perspective"):
        return x0, y0, jnp.stack(_affine(coef, c0, c1, c2)), None
    _, b, c = _affine(coef, jnp.zeros_like(c0), (c1 - c0) * k[1][None], (c2 - c0) * k[2][None])
    return x0, y0, jnp.stack([c0, b, c]), jnp.stack(_affine(coef, *k))


def interpolate_faces(
    camera: Camera,
    face_id: Int[Array, "H W"],
    interpolant: tuple[Array, Array, Float[Array, "3 C F"], Float[Array, "3 F"] | None],
) -> tuple[list[Float[Array, "P"]], Float[Array, "P"] | None]:
    """`face_interpolant`'s functions at every pixel centre, row-major.

    **Returns:** `(values, den)`: the interpolated attributes, `C` rows `(P,)`, finite but
    meaningless on the background (face 0 stands in there); and the denominator `(P,)`, 1 on
    the background (`None` for affine interpolants). For perspective interpolation `den` is
    `1 / w`, `w` the depth of the fragment. Rows, not a `(C, P)` stack: a division ends each
    one, so XLA computes it once (with its gathers) instead of redoing it in every consumer.
    """
    x0, y0, num, den = interpolant
    fid = face_id.reshape(-1)
    safe = jnp.maximum(fid, 0)

    def at(row):
        return row.at[safe].get(mode="promise_in_bounds")

    px, py = pixel_centres(camera, x0.dtype)
    u, v = px.reshape(-1) - at(x0), py.reshape(-1) - at(y0)
    if den is None:
        return [at(a) + at(b) * u + at(c) * v for a, b, c in num.transpose(1, 0, 2)], None
    # Face 0 stands in for the background: keep its denominator's zeros out of gradients.
    q = jnp.where(fid >= 0, at(den[0]) + at(den[1]) * u + at(den[2]) * v, 1)
    return [at(a) + (at(b) * u + at(c) * v) / q for a, b, c in num.transpose(1, 0, 2)], q


def pixel_rays(camera: Camera, dtype) -> Float[Array, "3 P"]:
    """Per pixel centre (row-major), the world-space ray `D` of a perspective camera scaled to unit depth.

    The point at depth `w` (along the forward axis) seen at the pixel is `eye + w D`: with
    `Camera.to_pixels`' conventions, `D = f + x_ndc tan(fov_y / 2) aspect s + y_ndc tan(fov_y / 2) u`.
    """
    s, up, f = camera.frame()
    t = jnp.tan(jnp.deg2rad(camera.fov_y) / 2)
    px, py = pixel_centres(camera, dtype)
    x_ndc = (px.reshape(-1) * (2 / camera.width) - 1) * (t * (camera.width / camera.height))
    y_ndc = (1 - py.reshape(-1) * (2 / camera.height)) * t
    return jnp.stack([f[i] + x_ndc * s[i] + y_ndc * up[i] for i in range(3)])


def _weights(coef, px, py, covered, perspective: bool):
    """Perspective-correct and screen-space barycentrics (3 rows each) and depth at pixel centres
    `(px, py)` of faces whose `_face_coefficients` are `coef` (gathered per pixel); 0 (inf) where
    not `covered`."""
    x0, y0, a0, b0, a2, b2, k0, k1, k2 = coef
    u, v = px - x0, py - y0
    lam1, lam2 = a2 * v - b2 * u, a0 * v - b0 * u
    lam = [jnp.where(covered, t, 0) for t in (1 - lam1 - lam2, lam1, lam2)]
    if perspective:
        q = [t * k for t, k in zip(lam, (k0, k1, k2))]
        qsum = jnp.where(covered, q[0] + q[1] + q[2], 1)
        bary = [jnp.where(covered, t / qsum, 0) for t in q]
        depth = jnp.where(covered, 1 / qsum, jnp.inf)
    else:
        bary = lam
        depth = jnp.where(covered, lam[0] * k0 + lam[1] * k1 + lam[2] * k2, jnp.inf)
    return bary, lam, depth


def _fragments(scene: Scene, face_id: Int[Array, "H W"]) -> Fragments:
    """Differentiable barycentrics and depth of the visible face at each pixel centre.

    Per face, `_face_coefficients`; per pixel, one 1-D gather of each and a few flops, on
    `(H * W,)` rows that XLA vectorises; the `(H, W, 3)` fields are transposed in at the end.
    Perspective-correct weights are `lam_k / w_k` normalised, depth `1 / sum(lam_k / w_k)`;
    orthographic ones are `lam` and `sum(lam_k w_k)`.
    """
    camera = scene.camera
    fid = face_id.reshape(-1)
    covered = fid >= 0
    safe = jnp.maximum(fid, 0)
    coef = tuple(c.at[safe].get(mode="promise_in_bounds") for c in _face_coefficients(camera, scene.mesh))
    px, py = pixel_centres(camera, coef[0].dtype)
    bary, lam, depth = _weights(coef, px.reshape(-1), py.reshape(-1), covered, camera.projection == "perspective")

    def field(rows):
        return jnp.stack(rows).T.reshape(*face_id.shape, 3)

    return Fragments(face_id=face_id, bary=field(bary), bary_screen=field(lam), depth=depth.reshape(face_id.shape))


def canvas_face_ids(scene: Scene, size: Int[Array, "2"], capacity: int, *, backend: str = "auto",
                    cull_backfaces: bool = False) -> Int[Array, "N"]:
    """`rasterize`'s face ids on a flat canvas: one program for every image size up to `capacity` pixels.

    The image is `size = (width, height)` (int32, may be traced) with the camera's other
    parameters; its static `width`, `height` are not read. **Returns:** `(capacity,)` int32,
    pixel `(i, j)`'s face at `i * width + j`, `-1` on the background and past the image.
    """
    check_option("backend", backend, BACKENDS)
    size = jnp.asarray(size, jnp.int32)
    window = _default_window(scene, capacity)

    def scatter(s):
        return _visibility(s, window, _chunk_size(s, window, capacity), cull_backfaces, (size, capacity))

    def compiled(s):
        x, y, w = s.camera.to_pixels(s.mesh.vertices, _float_size(size, s))
        return _compiled.canvas_face_ids(x, y, w, s.mesh.faces, s.camera.near, size, capacity=capacity,
                                         perspective=s.camera.projection == "perspective",
                                         cull_backfaces=cull_backfaces)

    return _either(scene, backend, scatter, compiled)


def pixel_fragments(scene: Scene, face: Int[Array, "P"], pixel: Int[Array, "P"], size: Int[Array, "2"]):
    """The fragments of face `face` at flat pixel `pixel` (`i * width + j`) of an image of `size`
    `(width, height)` (may be traced): `(bary (3, P), bary_screen (3, P), depth (P,))`, as
    `rasterize` gives them there (`face < 0`: the background, zero weights and infinite depth)."""
    camera = scene.camera
    size = jnp.asarray(size, jnp.int32)
    covered = face >= 0
    safe = jnp.maximum(face, 0)
    coef = tuple(c.at[safe].get(mode="promise_in_bounds")
                 for c in _face_coefficients(camera, scene.mesh, _float_size(size, scene)))
    row, col = jnp.divmod(pixel, size[0])
    dtype = coef[0].dtype
    bary, lam, depth = _weights(coef, col.astype(dtype) + 0.5, row.astype(dtype) + 0.5, covered,
                                camera.projection == "perspective")
    return jnp.stack(bary), jnp.stack(lam), depth
