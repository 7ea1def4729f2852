"""Turning targets and scenes into a fit problem: the pixels that count, their weights and terms."""

import contextlib
import contextvars
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

import diffphong as dp
from diffphong import exported
from diffphong import jit
from diffphong.lighting import (canvas_face_ids, face_visibility, front_facing, pixel_fragments, point_visibility,
                                vertex_visibility)

from ._batch import recorded, shared
from ._encoding import FLOAT64, Encoding, of_array, of_file
from ._linear import BRIGHT, start_sample
from ._terms import Terms, pixel_terms, scene_geometry, select_rows
from ._tiles import over_tiles, row_class, rows_slice, tile_rows, tiles_for, untile


class FitError(dp.DiffPhongError):
    """A fit's inputs are inconsistent or carry no information (the message says which)."""


@dataclass(frozen=True)
class View:
    """One target image and its scene, after masking. `pixels` index the flat `(H * W)` image."""

    scene: dp.Scene
    target: np.ndarray  # (H, W, 3) as given, linear
    pixels: np.ndarray  # (P_v,) int
    weight: np.ndarray  # (P_v, 3)
    saturated: int
    nonfinite: int
    encoding: Encoding = FLOAT64  # how the target was stored (`fitting._encoding`)
    edges: int = 0  # covered pixels left out as partial (`partial_pixels`)


@dataclass(frozen=True)
class Problem:
    """All views stacked: `P` rows (padded), terms, targets, weights."""

    views: tuple[View, ...]
    terms: Terms
    target: jnp.ndarray  # (P, 3)
    weight: jnp.ndarray  # (P, 3)
    num_residuals: int  # residuals with non-zero weight
    scale: float  # `target` is the counted target divided by this power of two
    peak: float  # the largest counted target value, in the targets' units
    weighted_peak: float  # the largest `sqrt(weight) |target|`, in the solve's units (target / scale)
    sample: tuple | None = None  # the start grid's target, weight and rows (`_linear.start_sample`)
    # Every value of every counted pixel counts, with weight 1 (no mask, weights or non-finite
    # values): `weight` is 1 on the counted rows and 0 on the padding, where terms and target are 0.
    unit_weight: bool = False

    @property
    def rows(self) -> int:
        return int(self.target.shape[0])

    @property
    def precision(self) -> float:
        """The machine epsilon of the coarsest of the solve's dtype and the targets' own floats.

        A float32 image (an EXR) fitted in float64 is known to ~1e-7 of its values: residuals
        below that are its rounding, not misfit.
        """
        dtypes = [self.target.dtype] + [v.target.dtype for v in self.views if np.issubdtype(v.target.dtype, np.floating)]
        # float32 values held in a float64 array (`fitting._encoding`) are known as well as a float32 array's
        dtypes += [np.dtype(np.float32) for v in self.views if v.encoding.kind == "float32"]
        return float(max(np.finfo(d).eps for d in dtypes))

    def resolution(self, rtol: float) -> float:
        """The relative level below which residuals are rounding, or where within its tolerance
        `rtol` a solve stopped: the larger of `precision` and `rtol`. The verdict floors the noise
        at `ROUNDING` times this (of the peak), and model selection its rmse (`fitting._select`)."""
        return max(self.precision, rtol)


def _name(kind: str, value, index: int) -> str:
    """How errors name an input: `target photo.png` for a path, `target 0 (array)` for an array."""
    if isinstance(value, (str, os.PathLike)):
        return f"{kind} {os.fspath(value)}"
    return f"{kind} {index} (array)"


def _load_target(t, name: str):
    """`(image (H, W, 3) float, saturated (H, W) bool, Encoding)` from a path or an array; errors say `name` (`_name`)."""
    if isinstance(t, (str, os.PathLike)):
        info = dp.read_image_info(t)
        saturated = info.saturated if info.ldr else np.zeros(info.image.shape[:2], bool)
        return np.asarray(info.image), saturated, of_file(info, t)
    a = np.asarray(t)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise FitError(f"{name} must be an (H, W, 3) or (H, W) image, got shape {a.shape}")
    if np.issubdtype(a.dtype, np.integer):
        # Integer arrays are LDR code values: decode sRGB, and the top code is saturated.
        top = np.iinfo(a.dtype).max
        return dp.srgb_to_linear(a / top), np.any(a == top, axis=-1), of_array(a)
    if not np.issubdtype(a.dtype, np.floating):
        raise FitError(f"{name} has unsupported dtype {a.dtype}")
    return a, np.zeros(a.shape[:2], bool), of_array(a)


JUMP = 4.0  # a depth step this many times both steps beside it on its line: an occluding edge
JUMP_DEPTH = 0.01  # ... and at least this fraction of the depth


def partial_pixels(depth: np.ndarray) -> np.ndarray:
    """Covered pixels whose footprint may cross a silhouette or an occluding edge `(H, W)` bool.

    An antialiased image (any camera, any renderer that integrates over the pixel) averages
    such a pixel over two surfaces, or a surface and the background, which no point-sampled
    model reproduces. From the rasterizer's depth `(H, W)` (`inf` on the background):

    - silhouettes: a covered pixel with a background pixel within 2 (its 5x5 neighbourhood).
      A footprint that reaches past a locally straight silhouette, by however little, has a
      background pixel centre that near; the 3x3 neighbourhood misses those covered to ~90%.
    - occluding edges: a depth step to a neighbour (along a row, column or diagonal) that is
      `JUMP` times both steps beside it on that line and at least `JUMP_DEPTH` of the depth (the
      surface does not continue across it, where a smooth surface's steps change slowly); the
      pixels either side of it, and their 8 neighbours.
    """
    covered = np.isfinite(depth)
    h, w = depth.shape
    pad = np.full((h + 4, w + 4), np.inf)
    pad[2:-2, 2:-2] = depth

    def at(dy, dx):
        return slice(2 + dy, 2 + dy + h), slice(2 + dx, 2 + dx + w)

    jump = np.zeros((h, w), bool)
    with np.errstate(invalid="ignore"):
        for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
            z0, z1 = pad[at(0, 0)], pad[at(dy, dx)]
            step = np.abs(z1 - z0)
            before, after = np.abs(z0 - pad[at(-dy, -dx)]), np.abs(pad[at(2 * dy, 2 * dx)] - z1)
            found = np.isfinite(step) & (step > JUMP * np.fmax(before, after)) & (step > JUMP_DEPTH * np.minimum(z0, z1))
            jump |= found & (np.isfinite(before) | np.isfinite(after))  # not a sliver 2 pixels long
    return covered & (_near(~covered, 2) | _near(jump, 1))


def crease_pixels(face_id: np.ndarray, faces: np.ndarray, source: np.ndarray) -> np.ndarray:
    """Covered pixels `(H, W)` bool whose footprint may cross a crease (a sharp edge: a cylinder's
    or a cone's rim), where the shading normal jumps: an antialiased image averages such a
    pixel over both sides' shading, which no point-sampled model reproduces.

    A mesh keeps an edge sharp by splitting its vertices (`Mesh.source_vertex`: copies share a
    source). A pixel and an 8-neighbour of it lie either side of a crease when their faces
    touch in the mesh as given (they share a source vertex) but not in the split one (they
    share no vertex): both are marked. Faces that share neither (smaller than a pixel) are
    not: the surface between them is not known to be sharp. None where nothing was split.
    """
    h, w = face_id.shape
    out = np.zeros((h, w), bool)
    if np.array_equal(source, np.arange(source.shape[0])):
        return out
    covered = face_id >= 0
    corners = np.where(covered[..., None], faces[np.maximum(face_id, 0)], -1)  # (H, W, 3) split vertices
    origins = np.where(covered[..., None], source[np.maximum(corners, 0)], -1)
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ys, yq = slice(0, h - dy), slice(dy, h)
        xs, xq = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
        a, b = corners[ys, xs], corners[yq, xq]
        pair = covered[ys, xs] & covered[yq, xq] & (face_id[ys, xs] != face_id[yq, xq])
        shared = (a[..., :, None] == b[..., None, :]).any(axis=(-1, -2))
        touch = (origins[ys, xs][..., :, None] == origins[yq, xq][..., None, :]).any(axis=(-1, -2))
        across = pair & touch & ~shared
        out[ys, xs] |= across
        out[yq, xq] |= across
    return out


def terminator_pixels(face_id: np.ndarray, scene: dp.Scene) -> np.ndarray:
    """Covered pixels `(H, W)` bool on a face that turns its back to a light while a vertex's
    shading normal still faces it (the shadow terminator of a mesh with smooth normals): the model
    lights the face (its shading normal sees the light), while a renderer that traces shadow rays
    from the face itself or asks its geometric normal (Mitsuba 3) leaves it dark. Each light's
    direction from the face's centroid. On the calibration's Mitsuba renders of convex meshes
    (cylinders, spheres, icospheres) they held the systematic residual of 7 of its 17 false alarms
    (1.0-8.3e-3 of the peak: up to 526 pixels at 256²). (Faces whose shading normal turns from the
    eye, where Mitsuba's BSDF is zero too, lie within `partial_pixels`' 2 pixels of the silhouette
    there: leaving them out changed none of those fits.)"""
    v = np.asarray(scene.mesh.vertices, np.float64)
    f = np.asarray(scene.mesh.faces)
    n = np.asarray(scene.mesh.vertex_normals, np.float64)[f]  # (F, 3, 3)
    geometric = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    centroid = v[f].mean(axis=1)
    turned = np.zeros(len(f), bool)
    for light in np.asarray(scene.lights.position, np.float64):
        to = light - centroid
        turned |= (np.einsum("fc,fc->f", geometric, to) < 0) & np.any(np.einsum("fkc,fc->fk", n, to) > 0, axis=1)
    return (face_id >= 0) & turned[np.maximum(face_id, 0)]


def _near(a: np.ndarray, r: int) -> np.ndarray:
    """Pixels within `r` (Chebyshev distance) of a true pixel of `a` `(H, W)` bool: the square
    dilation, as one along the rows and one along the columns."""
    h, w = a.shape
    p = np.zeros((h, w + 2 * r), bool)
    p[:, r : r + w] = a
    rows = np.zeros((h + 2 * r, w), bool)
    for dx in range(2 * r + 1):
        rows[r : r + h] |= p[:, dx : dx + w]
    out = np.zeros((h, w), bool)
    for dy in range(2 * r + 1):
        out |= rows[dy : dy + h]
    return out


BLEED = 4.0  # standard errors of the far ring's mean
BLEED_PIXELS, BLEED_SHARE = 8, 0.05  # near-ring pixels off an exact one-valued background that make a bleed
LAGS, BAND, MIN_BAND = 2, 6, 50  # `mean_difference_spread`: the lags, the band's outer edge, its fewest pixels


def shadow_edges(raster: "Raster", visible) -> np.ndarray:
    """Covered pixels `(H, W)` bool with a covered 8-neighbour that some light's visibility (Phong shading's, on
    the view's canvas: `_visibility_of`) tells apart: an antialiased target averages their footprint over
    light and shadow, which the point-sampled model cannot reproduce. (Where the light turns from the
    normal, the visibility turns 0 with no edge in the image: those pixels are left out too, a line a
    pixel wide.)"""
    h, w = raster.face_id.shape
    covered = raster.covered
    seen = np.asarray(visible)[:, : h * w].reshape(-1, h, w)
    out = np.zeros((h, w), bool)
    pad = lambda x, fill: np.pad(x, 1, constant_values=fill)  # noqa: E731
    for lit in seen:
        lit_p, cov_p = pad(lit, False), pad(covered, False)
        for di in range(3):
            for dj in range(3):
                out |= cov_p[di : di + h, dj : dj + w] & (lit_p[di : di + h, dj : dj + w] != lit)
    return out & covered


def background_rings(covered: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The uncovered pixels touching the silhouette (8-neighbours of a covered pixel), those 3-4
    pixels out, and the band 3-`BAND` pixels out, as flat pixel indices: what `bleeds` compares, and
    where it reads the noise's autocovariance (`mean_difference_spread`)."""
    beyond = ~_near(covered, 2)
    return (np.flatnonzero(~covered & _near(covered, 1)), np.flatnonzero(_near(covered, 4) & beyond),
            np.flatnonzero(_near(covered, BAND) & beyond))


def bleeds(target: np.ndarray, covered: np.ndarray, rings: tuple | None = None) -> bool:
    """Whether the object bleeds into the background pixels next to it: a target averaged over
    each pixel's footprint (antialiased: a camera, most renderers), not point-sampled.

    The uncovered pixels touching the silhouette (8-neighbours of a covered pixel) are compared
    with those 3-4 pixels out: where the image was point-sampled (diffphong's own renders,
    OpenGL without multisampling) both hold the same background (zero, or zero plus noise);
    an antialiased image's near ring holds part of the object. True when a channel's near mean
    differs from the far one by more than `BLEED` standard errors (and rounding); also when
    there is no far ring to compare with (the object fills the image), where it cannot be told;
    and when the far ring holds one exact value and at least `BLEED_PIXELS` (and `BLEED_SHARE`) of
    the near ring's pixels differ from it.
    """
    ring, far, band = background_rings(covered) if rings is None else rings
    flat = np.asarray(target).reshape(-1, np.shape(target)[-1])
    a, b = (np.take(flat, m, axis=0).astype(np.float64) for m in (ring, far))  # the two rings' pixels only
    ok_a, ok_b = np.all(np.isfinite(a), axis=-1), np.all(np.isfinite(b), axis=-1)
    a, b, kept = a[ok_a], b[ok_b], (ring[ok_a], far[ok_b])
    if len(a) < 8 or len(b) < 8:
        return True
    if np.all(b == b[0]):  # a background of one exact value (no noise): any bleed is exact too
        # A point-sampled renderer leaves the near ring at that value (OpenGL: 0 of ~90 pixels in
        # each of 120 renders at 40²); an antialiased one leaves part of the object in it where the
        # silhouette is lit (Mitsuba at 40²: 16-35 of ~100, too sparse for the means' test below).
        if np.sum(np.any(a != b[0], axis=-1)) >= max(BLEED_PIXELS, BLEED_SHARE * len(a)):
            return True
    scale = max(float(np.max(np.abs(a))), float(np.max(np.abs(b))), 1e-300)
    a, b = a / scale, b / scale  # a peak of 1: the variances' squares cannot overflow
    spread = np.sqrt(np.var(a, axis=0) / len(a) + np.var(b, axis=0) / len(b))  # the difference's standard error
    # ... for correlated noise, from the background's autocovariance (the larger: no bleed from a lower one)
    correlated = mean_difference_spread(target, covered.shape, band, *kept)
    if correlated is not None:
        spread = np.maximum(spread, correlated / scale)
    return bool(np.any(np.abs(a.mean(axis=0) - b.mean(axis=0)) > BLEED * spread + 1e-12))


def mean_difference_spread(target: np.ndarray, shape: tuple, band: np.ndarray, a: np.ndarray,
                           b: np.ndarray) -> np.ndarray | None:
    """Per channel, the standard deviation of (mean over pixel set `a`) - (mean over `b`) (flat indices) for
    noise of the background's own autocovariance `C` at lags up to `LAGS` (zero beyond), estimated over the
    `band` (flat indices: `background_rings`' third, 3-`BAND` pixels from the object, where no
    antialiasing reaches) of an image of `shape` `(H, W)`: `Var = sum C(p - q) w_p w_q` over
    the pairs of `a` and `b` (weights `1/|a|`, `-1/|b|`), counted per lag by shifting their masks. None
    where the band holds fewer than `MIN_BAND` pixels.

    `bleeds` compares the two rings' means. Their standard error as for independent pixels is too small
    for blurred or binned noise (a demosaiced photograph, a resampled render), which has fewer
    independent pixels: with it, 1% noise blurred by the 3x3 binomial kernel read as a bleed in 14 of 200
    of the calibration's point-sampled scenes, binned 2x2 in 8, and their silhouettes were left out."""
    h, w = shape
    values = np.asarray(target).reshape(h * w, -1)
    inside = values[band].astype(np.float64)
    finite = np.all(np.isfinite(inside), axis=-1)
    at, inside = band[finite], inside[finite]
    if at.size < MIN_BAND:
        return None
    e = inside - inside.mean(axis=0)
    unit = max(float(np.max(np.abs(e))), 1e-300)
    e = e / unit  # a peak of 1: the products cannot overflow (targets of 1e200)
    index = np.full(h * w, -1, np.int64)  # a pixel's place in the band
    index[at] = np.arange(at.size)
    weight = np.zeros(h * w)
    weight[a] = 1.0 / len(a)
    weight[b] = -1.0 / len(b)
    sets = np.concatenate([a, b])
    var = np.zeros(values.shape[-1])

    def moved(p, dy, dx):  # the flat indices p that have a pixel (dy, dx) on in the image, and those pixels
        y, x = np.divmod(p, w)
        ok = (y + dy < h) & (x + dx >= 0) & (x + dx < w)
        return p[ok], (p + dy * w + dx)[ok]

    for dy in range(0, LAGS + 1):
        for dx in range(-LAGS if dy else 0, LAGS + 1):
            p, q = moved(at, dy, dx)
            p, q = index[p], index[q]
            p = p[q >= 0], q[q >= 0]
            if p[0].size < MIN_BAND:
                continue
            c = np.sum(e[p[0]] * e[p[1]], axis=0) / p[0].size  # C(dy, dx)
            p, q = moved(sets, dy, dx)
            times = float(np.sum(weight[p] * weight[q]))  # sum over p of w_p w_(p + lag)
            var += c * times * (1 if dy == dx == 0 else 2)  # the lag and its opposite
    return unit * np.sqrt(np.maximum(var, 0.0))


def rim_as_background(target: np.ndarray, covered: np.ndarray, rings: tuple | None = None) -> np.ndarray:
    """Covered pixels `(H, W)` bool beside the silhouette (an uncovered 8-neighbour) that hold exactly the
    value of a background of one value: pixels another point-sampling renderer left uncovered where
    ours covers them (rasterization rules differ on the rim: OpenGL's, from float32 vertices, leaves 2
    of the sphere's 47,000 at 256², which put ra 1e-3 off in a fit). None unless every pixel of the far
    background ring (`background_rings`) holds that one value (a noisy background has no exact value)."""
    out = np.zeros(covered.shape, bool)
    _, far, _ = background_rings(covered) if rings is None else rings
    flat = np.asarray(target).reshape(-1, np.shape(target)[-1])
    b = np.take(flat, far, axis=0)
    if len(b) < 8 or not np.all(b == b[0]):
        return out
    rim = covered & _near(~covered, 1)
    return rim & np.all(np.asarray(target).reshape(covered.shape + (-1,)) == b[0], axis=-1)


TIE_SHIFT = 1 / 128  # pixels: twice the vertex snapping of a rasterizer with 8 subpixel bits (OpenGL's, Direct3D's)


def shifted_cameras(camera: dp.Camera, shift: float = TIE_SHIFT) -> list[dp.Camera]:
    """The camera with its image moved by `shift` pixels left, right, up and down: a perspective camera
    turned about its eye by `shift / f` (f the focal length in pixels; about its true up or right axis,
    so the image does not roll), which moves a point's image by `shift (1 + t^2)` (t the tangent of its
    angle off the axis along the move: at most 1.2 shift at fov 50); an orthographic one moved across
    its view by `shift` pixels' width."""
    eye, target = np.asarray(camera.eye, np.float64), np.asarray(camera.target, np.float64)
    f = (target - eye) / np.linalg.norm(target - eye)  # `Camera.frame`, on the host (no programs)
    s = np.cross(f, np.asarray(camera.up, np.float64))
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    if camera.projection == "perspective":
        step = shift * 2 * np.tan(np.deg2rad(float(camera.fov_y)) / 2) / camera.height * np.linalg.norm(target - eye)
        moved = [(eye, target + sign * step * axis) for axis in (s, u) for sign in (-1, 1)]
    else:
        step = shift * float(camera.ortho_height) / camera.height
        moved = [(eye + sign * step * axis, target + sign * step * axis) for axis in (s, u) for sign in (-1, 1)]
    up = u.astype(np.asarray(camera.up).dtype)  # the true up: a turn then neither rolls the image nor stretches it
    return [dp.Camera(e.astype(camera.eye.dtype), t.astype(camera.target.dtype), up, camera.fov_y, camera.width, camera.height,
                      camera.projection, camera.ortho_height, camera.near) for e, t in moved]


def tie_pixels(face_id: np.ndarray, shifted: list[np.ndarray], faces: np.ndarray, smooth: bool) -> np.ndarray:
    """Covered pixels `(H, W)` bool whose surface a rasterizer's rounding may change: a sample point
    moved by `TIE_SHIFT` pixels (`shifted`: the face ids `(H, W)` under `shifted_cameras`) falls on
    another face that the shading does not continue across: a face behind or in front (an occluding
    edge or a sliver of a nearer surface), across a crease, or (`smooth` False: flat shading) any
    other face. With smooth (Gouraud or Phong) shading a face that shares an edge with the pixel's
    own continues its shading. A point-sampled renderer whose vertices snap to 1/256 pixel (OpenGL)
    gives such a pixel the other surface: measured on the OpenGL peer's renders, one pixel in a
    few hundred renders, off by 10-70% of the peak, was all that separated them from ours."""
    flat = face_id.reshape(-1)
    out = np.zeros(face_id.shape, bool)
    for other in shifted:
        other = other.reshape(-1)
        at = np.flatnonzero((other != flat) & (other >= 0) & (flat >= 0))
        if smooth:
            a, b = faces[flat[at]], faces[other[at]]
            shared = (a[:, :, None] == b[:, None, :]).any(axis=-1).sum(axis=-1)
            at = at[shared < 2]
        out.reshape(-1)[at] = True
    return out


def _per_view(value, n: int, name: str, shapes) -> tuple[list, list]:
    """A mask/weights argument as one array (or None) per view, shape-checked, and their names (`_name`)."""
    if value is None:
        return [None] * n, [None] * n
    values = list(value) if isinstance(value, (list, tuple)) else [value] * n
    if len(values) != n:
        raise FitError(f"{name}: got {len(values)} for {n} target(s)")
    out, labels = [], []
    for i, (v, (h, w)) in enumerate(zip(values, shapes)):
        label = _name(name, v, i)
        labels.append(label)
        if isinstance(v, (str, os.PathLike)):
            v = dp.read_image(v)
            v = v[..., 0] if name == "mask" else v
        v = np.asarray(v)
        if v.shape not in ((h, w), (h, w, 1), (h, w, 3)):
            raise FitError(f"{label} has shape {v.shape}; expected ({h}, {w}) or ({h}, {w}, 3) like its target")
        v = np.broadcast_to(v.reshape(h, w, -1), (h, w, 3)).astype(np.float64)
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise FitError(f"{label} must be finite and non-negative")
        out.append(v)
    return out, labels


class _LRU(OrderedDict):
    """A dict that keeps only its `maxsize` most recently used entries; safe to share between
    threads (`fit_many(batch="threads")`): read entries with `lookup`."""

    def __init__(self, maxsize: int):
        super().__init__()
        self.maxsize = maxsize
        self._lock = threading.RLock()

    def lookup(self, key, default=None):
        """The entry for `key` (now the most recently used), or `default`."""
        with self._lock:
            if key not in self:
                return default
            self.move_to_end(key)
            return super().__getitem__(key)

    def __getitem__(self, key):
        with self._lock:
            value = super().__getitem__(key)
            self.move_to_end(key)
            return value

    def __setitem__(self, key, value):
        with self._lock:
            super().__setitem__(key, value)
            self.move_to_end(key)
            while len(self) > self.maxsize:
                self.popitem(last=False)


# The last rasterizations and terms, for the next fit of the same scene objects (a study fits
# many targets of one scene). Scenes are immutable (equinox modules of JAX arrays), so the same
# object renders the same fragments; entries are matched by identity and keep their scene alive,
# hence the small bound, in entries and in bytes.
_REUSE_BYTES = 16 << 20  # a 512² fit's; larger ones are not kept
_RASTERIZED = _LRU(4)  # id(scene) -> (scene, Raster)
_TERMS: dict = {}  # "last" -> (scenes, static, local, view_of, terms)


def _nbytes(tree) -> int:
    return sum(getattr(x, "nbytes", 0) for x in jax.tree.leaves(tree))


def canonical(scene: dp.Scene) -> dp.Scene:
    """The scene with its camera's (static) image size set to 1 x 1: the fit's programs take the
    size as data (`Raster.size`), so that scenes of every image size share their programs."""
    c = scene.camera
    camera = dp.Camera(c.eye, c.target, c.up, c.fov_y, 1, 1, c.projection, c.ortho_height, c.near)
    return dp.Scene(scene.mesh, camera, scene.lights, scene.ambient)


@dataclass(frozen=True)
class Raster:
    """A view's rasterization for a fit: its face ids on the host (`(H, W)`, -1 on the background),
    its depth on the device (a flat canvas, `_rasterize`), the canonical scene and the size."""

    face_id: np.ndarray
    depth: jax.Array
    scene: dp.Scene  # `canonical`
    size: np.ndarray  # (2,) int32: (width, height)

    @property
    def covered(self) -> np.ndarray:
        return self.face_id >= 0

    def depth_image(self) -> np.ndarray:
        """The depth `(H, W)` (`inf` on the background)."""
        h, w = self.face_id.shape
        return np.asarray(self.depth)[: h * w].reshape(h, w)


def _rasterized(scene) -> Raster:
    """`_rasterize` of the scene (a stored program of its size class), or what it gave this scene object before."""
    hit = _RASTERIZED.lookup(id(scene))
    if hit is not None and hit[0] is scene:
        return hit[1]
    out = _raster_of(scene)
    if _nbytes(out) <= _REUSE_BYTES:
        _RASTERIZED[id(scene)] = (scene, out)
    return out


def _raster_of(scene) -> Raster:
    h, w = scene.camera.shape
    capacity = row_class(h * w)  # the canvas: the same classes as the rows (`fitting._tiles`)
    size = np.asarray([w, h], np.int32)
    args = (canonical(scene), size, np.int32(tiles_for(h * w, capacity)))
    face_id, depth = exported("rasterize", partial(_rasterize, capacity=capacity), args, static=capacity)(*args)
    return Raster(np.asarray(face_id)[: h * w].reshape(h, w), depth, args[0], size)


def _ties(scene, raster: Raster, smooth: bool) -> np.ndarray:
    """`tie_pixels` of the scene's view: four more runs of its rasterization program (`shifted_cameras`)."""
    shifted = [_raster_of(dp.Scene(scene.mesh, c, scene.lights, scene.ambient)).face_id
               for c in shifted_cameras(scene.camera)]
    return tie_pixels(raster.face_id, shifted, np.asarray(scene.mesh.faces), smooth)


@jit(static_argnames="options")
def _visibility_program(scene, size, face_id, *, options: dp.RenderOptions):
    """With `options.shadows`, the visibility a fit's terms multiply by, of `scene` (`canonical`): flat
    shading's at the faces `(M, F)`, Gouraud's at the vertices (front and back `(M, V)`, back `None`
    unless two-sided), Phong's at the canvas pixels `(M, capacity)` of the face ids `face_id` (the
    view's, -1 past them) of an image of `size`; bool. One call per scene: every fit of it reuses it."""
    if options.shading == "flat":
        return face_visibility(scene, options) > 0
    if options.shading == "gouraud":
        back = vertex_visibility(scene, options, flip=True) > 0 if options.two_sided else None
        return vertex_visibility(scene, options) > 0, back
    pixel = jnp.arange(face_id.shape[0], dtype=jnp.int32)
    safe = jnp.maximum(face_id, 0)
    bary, lam, _ = pixel_fragments(scene, safe, pixel, size)
    facing = front_facing(scene) if options.two_sided else None
    points = lam if options.interpolation == "screen" else bary
    return point_visibility(scene, safe, points, options, facing=facing, covered=face_id >= 0) > 0


_VISIBLE = _LRU(4)  # (id(scene), what decides it) -> (scene, visibility), as `_RASTERIZED`


def _deciding(options: dp.RenderOptions) -> dp.RenderOptions:
    """What decides the rays: not the specular model, nor (but for Phong) the interpolation."""
    phong = options.shading == "phong"
    return options.replace(specular="phong", interpolation=options.interpolation if phong else "perspective")


def visibility_at(raster: Raster, options: dp.RenderOptions, scene: dp.Scene):
    """`_visibility_program` of `scene` (`canonical`: the raster's, or it with other lights) at the
    raster's face ids (a stored program); `None` without shadows."""
    if not options.shadows:
        return None
    decides = _deciding(options)
    h, w = raster.face_id.shape
    phong = options.shading == "phong"
    canvas = np.full(row_class(h * w) if phong else 1, -1, np.int32)
    if phong:
        canvas[: h * w] = raster.face_id.reshape(-1)
    args = (scene, raster.size, canvas)
    return exported("visibility", partial(_visibility_program, options=decides), args, static=decides)(*args)


def _visibility_of(raster: Raster, options: dp.RenderOptions):
    """`visibility_at` the raster's own scene, or what it gave that scene object before for the same
    shading, two-sidedness and (Phong) interpolation; `None` without shadows."""
    if not options.shadows:
        return None
    key = (id(raster.scene), _deciding(options))
    hit = _VISIBLE.lookup(key)
    if hit is not None and hit[0] is raster.scene:
        return hit[1]
    out = visibility_at(raster, options, raster.scene)
    _VISIBLE[key] = (raster.scene, out)
    return out


def _terms_reused(rasters, local, view_of, tiles: int, options, dtype) -> tuple:
    """`_terms_at` (a stored program): the terms (tiled: `tiles` of their class's tiles hold rows)
    and highlight rows, or what the last call gave for the same rasterizations, options and row
    layout (the same counted pixels)."""
    static = (options, str(dtype))
    hit = _TERMS.get("last")
    if (hit is not None and len(hit[0]) == len(rasters) and all(a is b for a, b in zip(hit[0], rasters))
            and hit[1] == static and np.array_equal(hit[2], local) and np.array_equal(hit[3], view_of)):
        return hit[4]
    count = np.int32(tiles)
    face = np.empty_like(local)
    for v, r in enumerate(rasters):  # each row's face, gathered here from the host's face ids
        mine = view_of == v
        face[mine] = r.face_id.reshape(-1)[local[mine]]
    face[view_of < 0] = rasters[0].face_id.reshape(-1)[local[0]]
    visible = tuple(_visibility_of(r, options) for r in rasters)
    args = (tuple(r.scene for r in rasters), np.stack([r.size for r in rasters]), face, local, view_of, count, visible)
    terms_at = partial(_terms_at, options=options, dtype=jnp.dtype(dtype))
    terms, bright = exported("terms", terms_at, args, static=static)(*args)
    out = Terms(terms.ambient, terms.diffuse, terms.coef, terms.base, terms.log, jax.device_put(count)), bright
    _TERMS.pop("last", None)
    if _nbytes(out) <= _REUSE_BYTES:
        _TERMS["last"] = (tuple(rasters), static, local, view_of, out)
    return out


_ONE_CALL: contextvars.ContextVar = contextvars.ContextVar("fitting_one_call", default=None)


@contextlib.contextmanager
def one_call():
    """Within the block, `build_problem` with the same arguments (the same target, scene, mask and
    weights objects) returns the problem it built before: a fit that builds one problem twice
    (`fit(free=...)`: the fit with the scene's lights, then the joint fit) builds it once. Only
    within the block, so a target changed in place between two calls is read again."""
    token = _ONE_CALL.set([])
    try:
        yield
    finally:
        _ONE_CALL.reset(token)


def build_problem(targets, scenes, *, shading, specular, interpolation, two_sided, mask, weights,
                  edges="auto", shadows=False) -> Problem:
    key, built = (shading, specular, interpolation, two_sided, edges, shadows), _ONE_CALL.get()
    objects = [tuple(x) if isinstance(x, (list, tuple)) else (x,) for x in (targets, scenes, mask, weights)]
    for k, o, problem in built or ():
        if k == key and all(len(a) == len(b) and all(x is y for x, y in zip(a, b)) for a, b in zip(o, objects)):
            return problem
    # Inside a batched fit_many, a fit replayed after its batch reuses the problem it built.
    problem = recorded(("build_problem", *key),
                       lambda: _build_problem(targets, scenes, shading=shading, specular=specular,
                                              interpolation=interpolation, two_sided=two_sided, mask=mask,
                                              weights=weights, edges=edges, shadows=shadows))
    if built is not None:
        built.append((key, objects, problem))
    return problem


_PARTIAL = _LRU(4)  # id(scene) -> (scene, partial pixels), as `_RASTERIZED`
_RINGS = _LRU(4)  # id(scene) -> (scene, background_rings), as `_RASTERIZED`
_TERMINATOR = _LRU(4)  # id(scene) -> (scene, terminator_pixels), as `_RASTERIZED`
_TIES = {smooth: _LRU(4) for smooth in (False, True)}  # id(scene) -> (scene, tie_pixels), as `_RASTERIZED`


def _of_scene(cache: _LRU, scene, make):
    """`make()`, or what it gave this scene object before (kept in `cache`, matched by identity)."""
    hit = cache.lookup(id(scene))
    if hit is not None and hit[0] is scene:
        return hit[1]
    out = make()
    cache[id(scene)] = (scene, out)
    return out


def _build_problem(targets, scenes, *, shading, specular, interpolation, two_sided, mask, weights,
                   edges="auto", shadows=False) -> Problem:
    single = not isinstance(targets, (list, tuple))
    targets = [targets] if single else list(targets)
    if not targets:
        raise FitError("no target given")
    scenes = list(scenes) if isinstance(scenes, (list, tuple)) else [scenes]
    if len(scenes) == 1 and len(targets) > 1:
        scenes = scenes * len(targets)
    if len(scenes) != len(targets):
        raise FitError(f"got {len(targets)} target(s) but {len(scenes)} scene(s); give one scene or one per target")
    for i, s in enumerate(scenes):
        if not isinstance(s, dp.Scene):
            raise FitError(f"scene {i} must be a diffphong.Scene, got {type(s).__name__}")
    names = [_name("target", t, i) for i, t in enumerate(targets)]
    loaded = [_load_target(t, name) for t, name in zip(targets, names)]
    for name, (img, *_), s in zip(names, loaded, scenes):
        if img.shape[:2] != s.camera.shape:
            raise FitError(f"{name} is {img.shape[1]}x{img.shape[0]} but its camera renders {s.camera.width}x{s.camera.height}")
    shapes = [s.camera.shape for s in scenes]
    masks, mask_names = _per_view(mask, len(targets), "mask", shapes)
    wts, weight_names = _per_view(weights, len(targets), "weights", shapes)
    dtype = jnp.result_type(*(s.mesh.vertices.dtype for s in scenes), *(s.camera.eye.dtype for s in scenes))
    options = dp.RenderOptions(shading, specular, interpolation, two_sided, shadows)
    views, rasters, simple = [], [], True  # simple: every value of every counted pixel counts, with weight 1
    for name, (img, sat, encoding), scene, m, w, by in zip(names, loaded, scenes, masks, wts,
                                                          zip(mask_names, weight_names)):
        # `shared`: once per scene object for all the fits of a batched fit_many (fitting._batch).
        raster = shared(("rasterize", id(scene)), lambda: _rasterized(scene))
        covered = raster.covered
        finite = np.isfinite(img)
        if not covered.any():
            raise FitError(f"{name}: the mesh covers no pixel of its camera's image")
        edge, every = 0, covered
        rings = None
        if edges == "auto":
            rings = shared(("rings", id(scene)), lambda: _of_scene(_RINGS, scene, lambda: background_rings(covered)))
        if edges == "exclude" or (edges == "auto" and bleeds(img, covered, rings)):
            compute = lambda: partial_pixels(raster.depth_image()) | crease_pixels(  # noqa: E731
                raster.face_id, np.asarray(scene.mesh.faces), np.asarray(scene.mesh.source_vertex))
            partial = shared(("partial", id(scene)), lambda: _of_scene(_PARTIAL, scene, compute))
            if shading != "flat" and not shadows:  # with shadows the model's own visibility decides them
                partial = partial | shared(("terminator", id(scene)), lambda: _of_scene(
                    _TERMINATOR, scene, lambda: terminator_pixels(raster.face_id, scene)))
            if shadows and shading == "phong":  # the footprints a hard shadow's edge crosses are partial too
                partial = partial | shadow_edges(raster, _visibility_of(raster, options))
            if np.any(partial & covered) and not np.all(partial | ~covered):  # keep them where nothing else is
                covered, edge = covered & ~partial, int(np.sum(partial & covered))
        elif edges == "auto":  # point-sampled: the rim pixels that hold the background's own value, and ties
            smooth = shading != "flat"
            ties = shared(("ties", id(scene), smooth),
                          lambda: _of_scene(_TIES[smooth], scene, lambda: _ties(scene, raster, smooth)))
            hole = rim_as_background(img, covered, rings) | ties
            if np.any(hole) and not np.all(hole | ~covered):
                covered, edge = covered & ~hole, int(np.sum(hole))
        if w is None and m is None and finite.all():
            # The common case, per pixel: every counted pixel's three values count, with weight 1.
            pixels = np.flatnonzero(covered & ~sat)
            weight, nonfinite = np.ones((pixels.size, 3)), 0
        else:
            simple = False
            weight = np.ones(img.shape, np.float64) if w is None else w.copy()
            if m is not None:
                weight *= m > 0
            weight *= covered[..., None] & finite & ~sat[..., None]
            pixels = np.flatnonzero(np.any(weight > 0, axis=-1).reshape(-1))
            weight, nonfinite = weight.reshape(-1, 3)[pixels], int(np.sum(~np.all(finite, axis=-1) & every))
        if pixels.size == 0:
            given = [b for b in by if b]
            by = " and ".join(given) + (" leaves" if len(given) == 1 else " leave") if given else (
                "its saturated and non-finite values leave")
            raise FitError(f"{name}: {by} no covered, finite, unsaturated pixel")
        rasters.append(raster)
        views.append(View(scene=scene, target=img, pixels=pixels, weight=weight, saturated=int(np.sum(sat & every)),
                          nonfinite=nonfinite, encoding=encoding, edges=edge))
    values = np.concatenate([np.take(v.target.reshape(-1, 3), v.pixels, axis=0) for v in views])
    wcat = np.concatenate([v.weight for v in views])
    used = values if simple else np.nan_to_num(values)[wcat > 0]
    peak = float(np.max(np.abs(used)))
    if peak == 0:
        raise FitError("the target is zero on every pixel that counts: nothing to fit")
    if np.ptp(used) == 0:
        raise FitError("the target is constant on every pixel that counts: the material is not identifiable")
    # Solve for target / scale, a power of two near its peak (exact in floating point), so
    # that targets of any magnitude (1e-100 or 1e150) meet the same well-scaled problem; the
    # linear coefficients scale back exactly.
    scale = float(2.0 ** np.round(np.log2(peak)))
    # Values that do not count (a NaN/Inf channel beside finite ones) are zeroed, not scaled.
    values = values / scale if simple else np.where(wcat > 0, np.nan_to_num(values), 0) / scale
    # The rows of the problem's size class: every problem of the class runs the same programs (`fitting._tiles`).
    rows = row_class(int(wcat.shape[0]))
    # The terms at the counted pixels only, gathered on the device: the image's other pixels are
    # never shaded, and nothing per pixel comes to the host and back.
    local, view_of = _row_layout(views, rows)
    stacked, bright = _terms_reused(rasters, local, view_of, tiles_for(int(wcat.shape[0]), rows), options, dtype)
    # Cast on the host and device_put: jnp.asarray of host data compiles a copy program.
    target, weight = _padded(values, rows, dtype), _padded(wcat, rows, dtype)
    sample = start_sample(np.asarray(bright)[: wcat.shape[0]], weight[: wcat.shape[0]])
    if sample is not None:
        at, used = sample
        sample = (np.take(target, at, axis=0, out=_aligned(at.shape + (3,), dtype)),
                  np.multiply(np.take(weight, at, axis=0), used[:, None], out=_aligned(at.shape + (3,), dtype)),
                  _padded(at, at.size, at.dtype))  # an aligned copy: no rows to append
    target, weight, sample = jax.device_put((target, weight, sample))  # one transfer, of aligned (shared) buffers
    return Problem(
        views=tuple(views),
        terms=stacked,
        target=target,
        weight=weight,
        num_residuals=values.size if simple else int(np.sum(wcat > 0)),
        scale=scale,
        peak=peak,
        weighted_peak=peak / scale if simple else float(np.max(np.sqrt(wcat) * np.abs(values))),
        sample=sample,
        unit_weight=simple,
    )


def _padded(a: np.ndarray, rows: int, dtype) -> np.ndarray:
    """`a` `(n, ...)` in `dtype` with zero rows appended up to `rows` (`np.pad` costs 10x this), `_aligned`."""
    out = _aligned((rows,) + a.shape[1:], dtype)
    out[: a.shape[0]] = a
    out[a.shape[0] :] = 0
    return out


ALIGNMENT = 64


def _aligned(shape: tuple, dtype) -> np.ndarray:
    """An uninitialised C-contiguous host array whose data starts on a 64-byte boundary.

    On the CPU, `jax.device_put` shares such a buffer instead of copying it (measured here:
    0.17 ms against 1.2-2.2 ms for the 2 MB of a 256^2 problem's target and weight); an
    array numpy allocated itself is only 16-byte aligned and is copied. The caller must not
    write to it once it is on the device.
    """
    dtype = np.dtype(dtype)
    size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    raw = np.empty(size + ALIGNMENT, np.uint8)
    start = (-raw.ctypes.data) % ALIGNMENT
    return raw[start : start + size].view(dtype).reshape(shape)


def put_rows(out: np.ndarray, pixels: np.ndarray, rows: np.ndarray) -> None:
    """`out[pixels] = rows` for C-contiguous `(N, C)` arrays of one dtype, through a one-field view of each row:
    numpy's row-wise fancy assignment costs 3x this."""
    rows = np.ascontiguousarray(rows, out.dtype)
    row = np.dtype((np.void, out.dtype.itemsize * out.shape[1]))
    out.view(row).reshape(-1)[pixels] = rows.view(row).reshape(-1)


@jit(static_argnames="capacity")
def _rasterize(scene, size, tiles, *, capacity: int):
    """A view's face ids and depth on a flat canvas of `capacity` pixels (`diffphong`'s
    `canvas_face_ids`, `pixel_fragments`; the depth over the `tiles` tiles that hold the image):
    one program for every image size of a class. `scene`: `canonical`; `size`: `(width, height)`."""
    face_id = canvas_face_ids(scene, size, capacity)
    tile = tile_rows(capacity)

    def one(start):
        pixel = start + jnp.arange(tile, dtype=jnp.int32)
        return (pixel_fragments(scene, rows_slice(face_id, start, tile, 0), pixel, size)[2],), (), ()

    (depth,), _, _ = over_tiles(one, tiles, tile, capacity)
    return face_id, untile(depth)


def _row_layout(views, rows: int):
    """Each row's pixel in its view's image and its view (-1 on the padding past the last view).

    Padding rows point at the first counted pixel (a covered one), so every row is shaded at a
    real fragment; `_terms_at` zeroes them.
    """
    local = np.full(rows, views[0].pixels[0], np.int32)
    view_of = np.full(rows, -1, np.int32)
    start = 0
    for v, view in enumerate(views):
        local[start : start + view.pixels.size] = view.pixels
        view_of[start : start + view.pixels.size] = v
        start += view.pixels.size
    return local, view_of


@jit(filter=True)
def _terms_at(scenes, sizes, face, local, view_of, tiles, visible, options: dp.RenderOptions, dtype) -> tuple[Terms, jax.Array]:
    """The views' terms stacked row by row (`_row_layout`), zero on the padding, in `dtype`; and
    which rows are highlight rows (`(P,)` bool: a specular base >= `_linear.BRIGHT`).

    `visible`: per view, with `options.shadows`, its visibility (`_visibility_of`: Phong shading's on
    the view's canvas, gathered at the rows here), else `None`.

    `scenes` (`canonical`) with their image `sizes` `(V, 2)`; per row, its face `face` and pixel
    `local` in its view `view_of`. Computed tile by tile over the `tiles` tiles that hold rows
    (`fitting._tiles`), the per-face and per-vertex geometry once: every view is shaded at all
    rows of a tile (each at its own pixels, elsewhere at its first one) and the rows of other
    views discarded. One program for any number of rows of a size class and any image sizes.
    """
    phong = options.shading == "phong"
    geometry = [scene_geometry(scene, options, None if phong else vis) for scene, vis in zip(scenes, visible)]
    first = [jnp.argmax(view_of == v) for v in range(len(scenes))]
    capacity = local.shape[0]
    tile = tile_rows(capacity)
    screen = options.interpolation == "screen"

    def view_rows(v, at, which, faces):
        """Rows `at`, `which`, `faces` as view v sees them: its own, elsewhere its first row's point."""
        mine = which == v
        f, p = jnp.where(mine, faces, face[first[v]]), jnp.where(mine, at, local[first[v]])
        bary, lam, _ = pixel_fragments(scenes[v], f, p, sizes[v])
        return mine, f, p, lam if screen else bary

    def one(start):
        at, which, faces = (rows_slice(x, start, tile, 0) for x in (local, view_of, face))
        out = None
        for v, scene in enumerate(scenes):
            mine, f, p, b = view_rows(v, at, which, faces)
            seen = None if not (phong and options.shadows) else jnp.take(visible[v], p, axis=1).astype(b.dtype)
            t = pixel_terms(geometry[v], scene, f, b, options, covered=mine & (which >= 0), visible=seen)
            out = t if out is None else select_rows(mine, t, out)
        out = jax.tree.map(lambda x: jnp.where(which >= 0, x, 0).astype(dtype), out)
        return (out.ambient, out.diffuse, out.coef, out.base, jnp.max(out.base, axis=0) >= BRIGHT), (), ()

    rows, _, _ = over_tiles(one, tiles, tile, capacity)
    rows = [untile(x) for x in rows]
    return Terms(*rows[:4]), rows[4]  # the log of the padded base, in dtype (LOG_ZERO past the last tile too)
