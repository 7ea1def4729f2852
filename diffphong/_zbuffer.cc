// The CPU z-buffer behind `rasterize(backend="compiled")`: an XLA FFI handler that maps
// per-vertex screen coordinates (x, y, w) and faces to the visible face id of every pixel
// centre. Coverage repeats the arithmetic of the JAX path in `_raster.py` operation for
// operation (edge setup, bounding boxes, the edge functions and the top-left rule), in the
// vertices' own precision, rounding each one as written: build it with -ffp-contract=off so
// that no multiply-add becomes an FMA. Depth takes one division where the JAX path takes
// seven (see draw_row), which moves it by a few ulps. (XLA fuses multiply-adds, so the two
// paths can differ where rounding decides: a centre within an ulp of an edge, a depth tie.)
//
// Inputs (leading batch axes `...` are shared by all, as vmap's "broadcast_all" makes them):
//   x, y, w  (..., V)     float32 or float64, one dtype for all four
//   faces    (..., F, 3)  int32 vertex indices
//   near     (...)        the camera's near distance
// Attributes: perspective (bool), cull_backfaces (bool), threads (int32, 0 = one per core).
// Result: face_id (..., H, W) int32, -1 on the background.
// (`DiffphongZBufferCanvas` below: the same with the size as data and a flat canvas result.)

#include <Python.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <new>
#include <string>
#include <system_error>
#include <thread>
#include <utility>
#include <vector>

#include "_threads.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using diffphong::parallel;

namespace {

// The image is cut into bands of this many full rows. Each face is binned to the bands that
// its rows meet, in increasing face id; a thread takes one band at a time and draws all of
// its faces before the next, so the band's depths (a buffer of kBandRows x width) and face
// ids stay in cache however the mesh orders its faces. Bands own disjoint pixels, so which
// thread draws one changes nothing in the result.
constexpr int64_t kBandRows = 16;
// Pixels of a row tested together, a whole number of SIMD registers of either precision.
constexpr int kLanes = 8;
// How many faces ahead of the one being drawn to prefetch.
constexpr int64_t kPrefetch = 8;

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define DIFFPHONG_AVX2 1
#define DIFFPHONG_INLINE inline __attribute__((always_inline))
#define DIFFPHONG_RESTRICT __restrict__
#else
#define DIFFPHONG_AVX2 0
#define DIFFPHONG_INLINE inline
#define DIFFPHONG_RESTRICT
#endif

// A face ready to draw. Edge k runs from its lexicographically smaller endpoint (ax, ay) by
// (dx, dy) and is evaluated as sigma * (dx * (py - ay) - dy * (px - ax)) in _raster.py;
// sigma is +-1, so with sdx = sigma * dx and sdy = sigma * dy the value
// sdx * (py - ay) - sdy * (px - ax) is bitwise the same up to the sign of a zero, which no
// test below can see. coef[k] is 1/w (perspective) or w of the vertex that edge k weighs.
template <typename T>
struct Face {
  T ax[3], ay[3], sdx[3], sdy[3], coef[3];
  bool top_left[3];
  int32_t j0, j1;
};

// First and last pixel index whose centre lies in [lo, hi], as `pixel_range` in _raster.py.
template <typename T>
DIFFPHONG_INLINE void pixel_range(T lo, T hi, int64_t n, int32_t* first, int32_t* last) {
  const T top = static_cast<T>(n);
  const T a = std::ceil(std::min(std::max(lo - T(0.5), T(-1)), top));
  const T b = std::floor(std::min(std::max(hi - T(0.5), T(-1)), top));
  *first = std::max<int32_t>(static_cast<int32_t>(a), 0);
  *last = std::min<int32_t>(static_cast<int32_t>(b), static_cast<int32_t>(n - 1));
}

// Edge setup of one face as `_edge_setup`/`_face_boxes`. Returns false where the face covers
// nothing (culled, degenerate or not finite). Conditions are combined with & and |, not
// && and ||: on a mesh in no particular order they are coin flips, and branches on them
// mispredict.
template <typename T>
DIFFPHONG_INLINE bool setup_face(const T* x, const T* y, const T* w, const int32_t* tri, T near, bool perspective,
                                 bool cull, int64_t width, int64_t height, Face<T>* t, int32_t* i0, int32_t* i1) {
  T vx[3], vy[3], vw[3];
  for (int k = 0; k < 3; ++k) {
    vx[k] = x[tri[k]];
    vy[k] = y[tri[k]];
    vw[k] = w[tri[k]];
  }
  const T area2 = (vx[1] - vx[0]) * (vy[2] - vy[0]) - (vx[2] - vx[0]) * (vy[1] - vy[0]);
  const bool valid = (vw[0] > near) & (vw[1] > near) & (vw[2] > near) & (area2 != 0) & std::isfinite(area2) &
                     ((area2 < 0) | !cull);
  if (!valid) return false;
  const T s = area2 > 0 ? T(1) : T(-1);
  for (int k = 0; k < 3; ++k) {
    const int n = (k + 1) % 3;
    const bool swap = (vx[n] < vx[k]) | ((vx[n] == vx[k]) & (vy[n] < vy[k]));
    const T sigma = swap ? -s : s;
    t->ax[k] = swap ? vx[n] : vx[k];
    t->ay[k] = swap ? vy[n] : vy[k];
    t->sdx[k] = sigma * (swap ? vx[k] - vx[n] : vx[n] - vx[k]);
    t->sdy[k] = sigma * (swap ? vy[k] - vy[n] : vy[n] - vy[k]);
    t->top_left[k] = (t->sdy[k] > 0) | ((t->sdy[k] == 0) & (t->sdx[k] < 0));
    // The weight of vertex k is the edge function of the opposite edge, (k + 1) % 3.
    const T wk = vw[(k + 2) % 3];
    t->coef[k] = perspective ? T(1) / wk : wk;
  }
  const T xlo = std::min(std::min(vx[0], vx[1]), vx[2]), xhi = std::max(std::max(vx[0], vx[1]), vx[2]);
  const T ylo = std::min(std::min(vy[0], vy[1]), vy[2]), yhi = std::max(std::max(vy[0], vy[1]), vy[2]);
  pixel_range(xlo, xhi, width, &t->j0, &t->j1);
  pixel_range(ylo, yhi, height, i0, i1);
  return true;
}

// The faces [lo, hi) of one batch element: their setup, and in count[band + 1] how many of
// them meet each band of rows.
template <typename T>
struct SetupWork {
  const T *x, *y, *w;
  const int32_t* faces;
  int64_t num_vertices, width, height;
  T near;
  bool perspective, cull;
  Face<T>* tris;
  int32_t *rows0, *rows1;
};

// Returns the first face with a vertex index out of range, or -1.
template <typename T>
DIFFPHONG_INLINE int64_t setup_range_impl(const SetupWork<T>& s, int64_t lo, int64_t hi, int64_t* count) {
  int64_t bad = -1;
  for (int64_t f = lo; f < hi; ++f) {
    const int32_t* tri = s.faces + 3 * f;
    s.rows0[f] = 1;
    s.rows1[f] = 0;
    const int64_t nv = s.num_vertices;
    if ((tri[0] < 0) | (tri[0] >= nv) | (tri[1] < 0) | (tri[1] >= nv) | (tri[2] < 0) | (tri[2] >= nv)) {
      if (bad < 0) bad = f;
      continue;
    }
    if (!setup_face(s.x, s.y, s.w, tri, s.near, s.perspective, s.cull, s.width, s.height, &s.tris[f], &s.rows0[f],
                    &s.rows1[f]))
      continue;
    // A face wholly above, below, left or right of the image has an empty range (first >
    // last) on that axis: it meets no band. Counted anyway, it took a slot in a band's list
    // that binning (which skips it) never filled. (-1 / kBandRows is 0: band 0.)
    if ((s.rows0[f] > s.rows1[f]) | (s.tris[f].j0 > s.tris[f].j1)) {
      s.rows0[f] = 1;
      s.rows1[f] = 0;
      continue;
    }
    for (int64_t band = s.rows0[f] / kBandRows; band <= s.rows1[f] / kBandRows; ++band) ++count[band + 1];
  }
  return bad;
}

template <typename T>
int64_t setup_range_generic(const SetupWork<T>& s, int64_t lo, int64_t hi, int64_t* count) {
  return setup_range_impl(s, lo, hi, count);
}

#if DIFFPHONG_AVX2
template <typename T>
__attribute__((target("avx2"))) int64_t setup_range_avx2(const SetupWork<T>& s, int64_t lo, int64_t hi,
                                                         int64_t* count) {
  return setup_range_impl(s, lo, hi, count);
}
#endif

bool have_avx2() {
#if DIFFPHONG_AVX2
  static const bool avx2 = __builtin_cpu_supports("avx2");
  return avx2;
#else
  return false;
#endif
}

template <typename T>
int64_t setup_range(const SetupWork<T>& s, int64_t lo, int64_t hi, int64_t* count) {
#if DIFFPHONG_AVX2
  if (have_avx2()) return setup_range_avx2(s, lo, hi, count);
#endif
  return setup_range_generic(s, lo, hi, count);
}

// Row i of one face into a row of depths z and face ids, kLanes pixels at a time (the inner
// loop is meant to become SIMD code). Per covered pixel, with lam_k the edge functions:
//   perspective  depth = sum(lam) / sum(lam / w),   orthographic  depth = sum(lam * w) / sum(lam),
// the depth of _raster.py, 1 / sum((lam / sum(lam)) / w) or sum((lam / sum(lam)) * w), with one
// division instead of seven; both round to within a few ulps of it, so the nearest face
// changes only where depths tie within rounding. Lanes outside [j0, j1] are masked; a chunk
// that would pass the end of the image row is moved back to end there, so that its lanes
// redo pixels already drawn by this face, which `depth < z` leaves as they are.
// Along a row each edge function is monotone in the column (so is its rounding), so the
// covered columns are one run: stop after it.
template <typename T, bool kPerspective, int L>
DIFFPHONG_INLINE void draw_row(const Face<T>& t, int32_t face, int64_t i, int32_t width, T* DIFFPHONG_RESTRICT z,
                               int32_t* DIFFPHONG_RESTRICT ids) {
  const T py = static_cast<T>(i) + T(0.5);
  // Locals, so that the compiler knows that the stores below cannot change them.
  const T ax0 = t.ax[0], ax1 = t.ax[1], ax2 = t.ax[2], sdy0 = t.sdy[0], sdy1 = t.sdy[1], sdy2 = t.sdy[2];
  const T c0 = t.coef[0], c1 = t.coef[1], c2 = t.coef[2];
  const T row0 = t.sdx[0] * (py - t.ay[0]), row1 = t.sdx[1] * (py - t.ay[1]), row2 = t.sdx[2] * (py - t.ay[2]);
  const int tl0 = t.top_left[0], tl1 = t.top_left[1], tl2 = t.top_left[2];
  const int32_t j0 = t.j0, j1 = t.j1;
  bool seen = false;
  for (int32_t c = j0; c <= j1; c += L) {
    const int32_t s = L > 1 ? std::min(c, width - L) : c;
    int any = 0;
    for (int l = 0; l < L; ++l) {
      const int32_t j = s + l;
      const T px = static_cast<T>(j) + T(0.5);
      const T v0 = row0 - sdy0 * (px - ax0), v1 = row1 - sdy1 * (px - ax1), v2 = row2 - sdy2 * (px - ax2);
      const int inside = (j >= j0) & (j <= j1) & ((v0 > 0) | ((v0 == 0) & tl0)) & ((v1 > 0) | ((v1 == 0) & tl1)) &
                         ((v2 > 0) | ((v2 == 0) & tl2));
      const T total = (v1 + v2) + v0;
      const T sum = (v1 * c1 + v2 * c2) + v0 * c0;
      const T depth = kPerspective ? total / sum : sum / total;
      const T old = z[j];
      // Faces arrive in increasing id, so strict < gives ties to the smaller id.
      const int win = inside & (depth < old);
      z[j] = win ? depth : old;
      ids[j] = win ? face : ids[j];
      any |= inside;
    }
    if (any) {
      seen = true;
    } else if (seen) {
      break;
    }
  }
}

// Rows i0..i1 of a face at most C columns wide, R rows x C columns at a time: on a dense mesh
// most faces cover a few pixels, and a chunk of one row would leave most lanes idle. The
// same arithmetic and masks as draw_row; the block is copied out of the band and back, and
// one that would pass the image's right edge or the band's last row is moved back inside,
// redoing pixels that this face has drawn already. Needs width >= C and r1 - r0 >= R.
template <typename T, bool kPerspective, int R, int C>
DIFFPHONG_INLINE void draw_block(const Face<T>& t, int32_t face, int32_t i0, int32_t i1, int32_t r0, int32_t r1,
                                 int32_t width, T* DIFFPHONG_RESTRICT z, int32_t* DIFFPHONG_RESTRICT ids) {
  constexpr int L = R * C;
  const T ax0 = t.ax[0], ax1 = t.ax[1], ax2 = t.ax[2], sdy0 = t.sdy[0], sdy1 = t.sdy[1], sdy2 = t.sdy[2];
  const T ay0 = t.ay[0], ay1 = t.ay[1], ay2 = t.ay[2], sdx0 = t.sdx[0], sdx1 = t.sdx[1], sdx2 = t.sdx[2];
  const T c0 = t.coef[0], c1 = t.coef[1], c2 = t.coef[2];
  const int tl0 = t.top_left[0], tl1 = t.top_left[1], tl2 = t.top_left[2];
  const int32_t j0 = t.j0, j1 = t.j1;
  const int32_t s = std::min(j0, width - C);
  for (int32_t i = i0; i <= i1; i += R) {
    const int32_t top = std::min(i, r1 - R);
    T* zb = z + static_cast<int64_t>(top - r0) * width + s;
    int32_t* ib = ids + static_cast<int64_t>(top - r0) * width + s;
    T zl[L];
    int32_t il[L];
    for (int r = 0; r < R; ++r) {
      std::memcpy(zl + r * C, zb + static_cast<int64_t>(r) * width, sizeof(T) * C);
      std::memcpy(il + r * C, ib + static_cast<int64_t>(r) * width, sizeof(int32_t) * C);
    }
    for (int l = 0; l < L; ++l) {
      const int32_t row = top + l / C, j = s + l % C;
      const T py = static_cast<T>(row) + T(0.5), px = static_cast<T>(j) + T(0.5);
      const T v0 = sdx0 * (py - ay0) - sdy0 * (px - ax0);
      const T v1 = sdx1 * (py - ay1) - sdy1 * (px - ax1);
      const T v2 = sdx2 * (py - ay2) - sdy2 * (px - ax2);
      const int inside = (j >= j0) & (j <= j1) & (row >= i0) & (row <= i1) & ((v0 > 0) | ((v0 == 0) & tl0)) &
                         ((v1 > 0) | ((v1 == 0) & tl1)) & ((v2 > 0) | ((v2 == 0) & tl2));
      const T total = (v1 + v2) + v0;
      const T sum = (v1 * c1 + v2 * c2) + v0 * c0;
      const T depth = kPerspective ? total / sum : sum / total;
      const int win = inside & (depth < zl[l]);
      zl[l] = win ? depth : zl[l];
      il[l] = win ? face : il[l];
    }
    for (int r = 0; r < R; ++r) {
      std::memcpy(zb + static_cast<int64_t>(r) * width, zl + r * C, sizeof(T) * C);
      std::memcpy(ib + static_cast<int64_t>(r) * width, il + r * C, sizeof(int32_t) * C);
    }
  }
}

// The faces binned to one band, in increasing id, drawn into its rows [r0, r1).
struct BandWork {
  int64_t r0, r1;
  int32_t width;
  const int32_t* rows0;
  const int32_t* rows1;
};

template <typename T, bool kPerspective, int L>
DIFFPHONG_INLINE void draw_band_impl(const BandWork& b, const Face<T>* faces, const int32_t* list, int64_t n,
                                     T* z, int32_t* ids) {
  for (int64_t e = 0; e < n; ++e) {
    const int32_t f = list[e];
#if DIFFPHONG_AVX2
    // A band's faces lie anywhere in the mesh's order: fetch them ahead of use.
    if (e + kPrefetch < n) {
      const int32_t g = list[e + kPrefetch];
      __builtin_prefetch(&faces[g]);
      __builtin_prefetch(reinterpret_cast<const char*>(&faces[g]) + sizeof(Face<T>) - 1);
      __builtin_prefetch(&b.rows0[g]);
      __builtin_prefetch(&b.rows1[g]);
    }
#endif
    const int64_t i0 = std::max<int64_t>(b.rows0[f], b.r0), i1 = std::min<int64_t>(b.rows1[f], b.r1 - 1);
    const int32_t cols = faces[f].j1 - faces[f].j0 + 1, rows = static_cast<int32_t>(b.r1 - b.r0);
    if (L > 1 && cols <= 2 && b.width >= 2 && rows >= 4) {
      draw_block<T, kPerspective, 4, 2>(faces[f], f, i0, i1, b.r0, b.r1, b.width, z, ids);
      continue;
    }
    if (L > 1 && cols <= 4 && b.width >= 4 && rows >= 2) {
      draw_block<T, kPerspective, 2, 4>(faces[f], f, i0, i1, b.r0, b.r1, b.width, z, ids);
      continue;
    }
    for (int64_t i = i0; i <= i1; ++i)
      draw_row<T, kPerspective, L>(faces[f], f, i, b.width, z + (i - b.r0) * b.width, ids + (i - b.r0) * b.width);
  }
}

// One copy of the drawing loop per instruction set; the arithmetic, hence the result, is the
// same in each (no FMA: -ffp-contract=off, and the avx2 target does not enable fma).
template <typename T, bool kPerspective>
void draw_band_generic(const BandWork& b, const Face<T>* faces, const int32_t* list, int64_t n, T* z, int32_t* ids) {
  if (b.width >= kLanes) {
    draw_band_impl<T, kPerspective, kLanes>(b, faces, list, n, z, ids);
  } else {
    draw_band_impl<T, kPerspective, 1>(b, faces, list, n, z, ids);
  }
}

#if DIFFPHONG_AVX2
template <typename T, bool kPerspective>
__attribute__((target("avx2"))) void draw_band_avx2(const BandWork& b, const Face<T>* faces, const int32_t* list,
                                                    int64_t n, T* z, int32_t* ids) {
  if (b.width >= kLanes) {
    draw_band_impl<T, kPerspective, kLanes>(b, faces, list, n, z, ids);
  } else {
    draw_band_impl<T, kPerspective, 1>(b, faces, list, n, z, ids);
  }
}
#endif

template <typename T, bool kPerspective>
void draw_band(const BandWork& b, const Face<T>* faces, const int32_t* list, int64_t n, T* z, int32_t* ids) {
#if DIFFPHONG_AVX2
  if (have_avx2()) return draw_band_avx2<T, kPerspective>(b, faces, list, n, z, ids);
#endif
  draw_band_generic<T, kPerspective>(b, faces, list, n, z, ids);
}

int choose_threads(int32_t requested, int64_t height, int64_t width, int64_t faces) {
  const int64_t bands = (height + kBandRows - 1) / kBandRows;
  int64_t n = requested;
  if (n <= 0) {
    // Starting a thread costs tens of microseconds: not worth it for tiny frames.
    if (height * width + faces < 32768) return 1;
    n = std::max(1u, std::thread::hardware_concurrency());
  }
  return static_cast<int>(std::max<int64_t>(1, std::min(n, bands)));
}

template <typename T>
ffi::Error zbuffer(const T* x, const T* y, const T* w, const int32_t* faces, const T* near, int32_t* out,
                   int64_t batch, int64_t num_vertices, int64_t num_faces, int64_t height, int64_t width,
                   bool perspective, bool cull, int32_t threads, int64_t stride = -1) {
  const int nthreads = choose_threads(threads, height, width, num_faces);
  const int64_t num_pixels = height * width;
  if (stride < 0) stride = num_pixels;
  const int64_t num_bands = (height + kBandRows - 1) / kBandRows;
  std::vector<Face<T>> tris;
  std::vector<int32_t> rows0, rows1;
  // Thread t sets up faces [F t / n, F (t + 1) / n) and bins them: starts[t] holds the offset
  // of each band's list in lists[t] (num_bands + 1 entries).
  // fills[t]: the next free slot of each band's list while binning. Everything but the lists
  // is allocated here; a failed allocation anywhere is a bad_alloc that ZBufferImpl reports.
  std::vector<std::vector<int64_t>> starts(nthreads), fills(nthreads);
  std::vector<std::vector<int32_t>> lists(nthreads);
  std::vector<std::vector<T>> depth(nthreads);
  tris.resize(num_faces);
  rows0.resize(num_faces);
  rows1.resize(num_faces);
  for (int t = 0; t < nthreads; ++t) {
    starts[t].resize(num_bands + 1);
    fills[t].resize(num_bands);
    depth[t].resize(kBandRows * width);
  }
  for (int64_t b = 0; b < batch; ++b) {
    const T* xb = x + b * num_vertices;
    const T* yb = y + b * num_vertices;
    const T* wb = w + b * num_vertices;
    const int32_t* fb = faces + b * num_faces * 3;
    int32_t* ids = out + b * stride;
    std::fill(ids + num_pixels, ids + stride, -1);  // a canvas's pixels past the image
    std::atomic<int64_t> bad_face{-1};
    std::atomic<bool> unfilled{false};
    ffi::Error error = parallel(nthreads, [&](int t) {
      const int64_t lo = num_faces * t / nthreads, hi = num_faces * (t + 1) / nthreads;
      std::vector<int64_t>& start = starts[t];
      std::fill(start.begin(), start.end(), 0);
      const SetupWork<T> work{xb, yb, wb, fb, num_vertices, width, height, near[b], perspective, cull,
                              tris.data(), rows0.data(), rows1.data()};
      const int64_t bad = setup_range(work, lo, hi, start.data());
      if (bad >= 0) bad_face.store(bad);
      for (int64_t band = 0; band < num_bands; ++band) start[band + 1] += start[band];
      lists[t].resize(start[num_bands]);
      std::vector<int64_t>& fill = fills[t];
      std::copy(start.begin(), start.end() - 1, fill.begin());
      for (int64_t f = lo; f < hi; ++f) {
        if (rows0[f] > rows1[f]) continue;
        for (int64_t band = rows0[f] / kBandRows; band <= rows1[f] / kBandRows; ++band)
          lists[t][fill[band]++] = static_cast<int32_t>(f);
      }
      // Every slot counted is filled, or a band would draw what its list held before.
      for (int64_t band = 0; band < num_bands; ++band) {
        if (fill[band] != start[band + 1]) unfilled.store(true);
      }
    }, "diffphong z-buffer");
    if (error.failure()) return error;
    if (bad_face.load() >= 0) {
      return ffi::Error::InvalidArgument("diffphong z-buffer: face " + std::to_string(bad_face.load()) +
                                         " has a vertex index outside 0.." + std::to_string(num_vertices - 1));
    }
    if (unfilled.load()) return ffi::Error::Internal("diffphong z-buffer: a band's face count and its faces disagree");
    std::atomic<int64_t> next_band{0};
    error = parallel(nthreads, [&](int t) {
      T* z = depth[t].data();
      for (int64_t band = next_band++; band < num_bands; band = next_band++) {
        const BandWork work{band * kBandRows, std::min(height, band * kBandRows + kBandRows),
                            static_cast<int32_t>(width), rows0.data(), rows1.data()};
        const int64_t n = (work.r1 - work.r0) * width;
        std::fill(z, z + n, std::numeric_limits<T>::infinity());
        std::fill(ids + work.r0 * width, ids + work.r0 * width + n, -1);
        // The setup threads' lists in turn: their face ranges are consecutive, so the
        // faces arrive in increasing id.
        for (int s = 0; s < nthreads; ++s) {
          const int64_t from = starts[s][band], to = starts[s][band + 1];
          if (perspective) {
            draw_band<T, true>(work, tris.data(), lists[s].data() + from, to - from, z, ids + work.r0 * width);
          } else {
            draw_band<T, false>(work, tris.data(), lists[s].data() + from, to - from, z, ids + work.r0 * width);
          }
        }
      }
    }, "diffphong z-buffer");
    if (error.failure()) return error;
  }
  return ffi::Error::Success();
}

int64_t product(ffi::Span<const int64_t> dims, size_t from, size_t to) {
  int64_t n = 1;
  for (size_t k = from; k < to; ++k) n *= dims[k];
  return n;
}

ffi::Error ZBufferImpl(ffi::AnyBuffer x, ffi::AnyBuffer y, ffi::AnyBuffer w, ffi::Buffer<ffi::S32> faces,
                       ffi::AnyBuffer near, ffi::ResultBuffer<ffi::S32> out, bool perspective, bool cull_backfaces,
                       int32_t threads) {
  const auto out_dims = out->dimensions();
  const auto x_dims = x.dimensions();
  const auto f_dims = faces.dimensions();
  if (out_dims.size() < 2 || x_dims.size() + 1 != out_dims.size() || f_dims.size() != out_dims.size() ||
      near.dimensions().size() + 2 != out_dims.size() || f_dims.back() != 3) {
    return ffi::Error::InvalidArgument(
        "diffphong z-buffer: expected x, y, w (..., V), faces (..., F, 3), near (...), result (..., H, W)");
  }
  const size_t nb = out_dims.size() - 2;
  const int64_t batch = product(out_dims, 0, nb);
  const int64_t height = out_dims[nb], width = out_dims[nb + 1];
  const int64_t num_vertices = x_dims.back(), num_faces = f_dims[nb];
  for (size_t k = 0; k < nb; ++k) {
    if (x_dims[k] != out_dims[k] || f_dims[k] != out_dims[k] || near.dimensions()[k] != out_dims[k]) {
      return ffi::Error::InvalidArgument("diffphong z-buffer: inputs disagree on the batch axes");
    }
  }
  const auto dtype = x.element_type();
  if (y.element_type() != dtype || w.element_type() != dtype || near.element_type() != dtype ||
      y.element_count() != x.element_count() || w.element_count() != x.element_count()) {
    return ffi::Error::InvalidArgument("diffphong z-buffer: x, y, w and near must share one dtype and shape");
  }
  if (num_faces > std::numeric_limits<int32_t>::max()) {
    return ffi::Error::InvalidArgument("diffphong z-buffer: too many faces for int32 ids");
  }
  if (height > std::numeric_limits<int32_t>::max() || width > std::numeric_limits<int32_t>::max()) {
    return ffi::Error::InvalidArgument("diffphong z-buffer: the image is too large");
  }
  int32_t* ids = out->typed_data();
  // No exception may leave the handler: XLA's side of the FFI is C.
  try {
    if (height <= 0 || width <= 0) {
      return ffi::Error::InvalidArgument("diffphong z-buffer: the image needs at least one row and one column, got " +
                                         std::to_string(height) + " x " + std::to_string(width));
    }
    if (dtype == ffi::DataType::F32) {
      return zbuffer<float>(x.typed_data<float>(), y.typed_data<float>(), w.typed_data<float>(), faces.typed_data(),
                            near.typed_data<float>(), ids, batch, num_vertices, num_faces, height, width, perspective,
                            cull_backfaces, threads);
    }
    if (dtype == ffi::DataType::F64) {
      return zbuffer<double>(x.typed_data<double>(), y.typed_data<double>(), w.typed_data<double>(),
                             faces.typed_data(), near.typed_data<double>(), ids, batch, num_vertices, num_faces,
                             height, width, perspective, cull_backfaces, threads);
    }
  } catch (const std::bad_alloc&) {
    return ffi::Error(ffi::ErrorCode::kResourceExhausted, "diffphong z-buffer: out of memory");
  } catch (const std::exception& e) {
    return ffi::Error::Internal(std::string("diffphong z-buffer: ") + e.what());
  }
  return ffi::Error::InvalidArgument("diffphong z-buffer: coordinates must be float32 or float64");
}

// The canvas form: the image's size comes as data, `size` (..., 2) = (width, height), and the
// result is a flat canvas (..., N), N >= width * height: pixel (i, j) at i * width + j, -1 past
// the image. One compiled program then serves every image size up to N pixels.
ffi::Error ZBufferCanvasImpl(ffi::AnyBuffer x, ffi::AnyBuffer y, ffi::AnyBuffer w, ffi::Buffer<ffi::S32> faces,
                             ffi::AnyBuffer near, ffi::Buffer<ffi::S32> size, ffi::ResultBuffer<ffi::S32> out,
                             bool perspective, bool cull_backfaces, int32_t threads) {
  const auto out_dims = out->dimensions();
  const auto x_dims = x.dimensions();
  const auto f_dims = faces.dimensions();
  const auto s_dims = size.dimensions();
  if (out_dims.size() < 1 || x_dims.size() != out_dims.size() || f_dims.size() != out_dims.size() + 1 ||
      near.dimensions().size() + 1 != out_dims.size() || s_dims.size() != out_dims.size() || s_dims.back() != 2 ||
      f_dims.back() != 3) {
    return ffi::Error::InvalidArgument(
        "diffphong z-buffer: expected x, y, w (..., V), faces (..., F, 3), near (...), size (..., 2), result (..., N)");
  }
  const size_t nb = out_dims.size() - 1;
  const int64_t batch = product(out_dims, 0, nb), capacity = out_dims[nb];
  for (size_t k = 0; k < nb; ++k) {
    if (x_dims[k] != out_dims[k] || f_dims[k] != out_dims[k] || near.dimensions()[k] != out_dims[k] ||
        s_dims[k] != out_dims[k]) {
      return ffi::Error::InvalidArgument("diffphong z-buffer: inputs disagree on the batch axes");
    }
  }
  const auto dtype = x.element_type();
  if (y.element_type() != dtype || w.element_type() != dtype || near.element_type() != dtype ||
      y.element_count() != x.element_count() || w.element_count() != x.element_count()) {
    return ffi::Error::InvalidArgument("diffphong z-buffer: x, y, w and near must share one dtype and shape");
  }
  if (dtype != ffi::DataType::F32 && dtype != ffi::DataType::F64) {
    return ffi::Error::InvalidArgument("diffphong z-buffer: coordinates must be float32 or float64");
  }
  const int64_t num_vertices = x_dims.back(), num_faces = f_dims[nb];
  if (num_faces > std::numeric_limits<int32_t>::max()) {
    return ffi::Error::InvalidArgument("diffphong z-buffer: too many faces for int32 ids");
  }
  const int32_t* sizes = size.typed_data();
  try {
    for (int64_t b = 0; b < batch; ++b) {
      const int64_t width = sizes[2 * b], height = sizes[2 * b + 1];
      if (height <= 0 || width <= 0 || height * width > capacity) {
        return ffi::Error::InvalidArgument("diffphong z-buffer: an image of " + std::to_string(width) + " x " +
                                           std::to_string(height) + " pixels does not fit a canvas of " +
                                           std::to_string(capacity));
      }
      int32_t* ids = out->typed_data() + b * capacity;
      const int32_t* fb = faces.typed_data() + b * num_faces * 3;
      ffi::Error error = ffi::Error::Success();
      if (dtype == ffi::DataType::F32) {
        const int64_t o = b * num_vertices;
        error = zbuffer<float>(x.typed_data<float>() + o, y.typed_data<float>() + o, w.typed_data<float>() + o, fb,
                               near.typed_data<float>() + b, ids, 1, num_vertices, num_faces, height, width,
                               perspective, cull_backfaces, threads, capacity);
      } else {
        const int64_t o = b * num_vertices;
        error = zbuffer<double>(x.typed_data<double>() + o, y.typed_data<double>() + o, w.typed_data<double>() + o,
                                fb, near.typed_data<double>() + b, ids, 1, num_vertices, num_faces, height, width,
                                perspective, cull_backfaces, threads, capacity);
      }
      if (error.failure()) return error;
    }
  } catch (const std::bad_alloc&) {
    return ffi::Error(ffi::ErrorCode::kResourceExhausted, "diffphong z-buffer: out of memory");
  } catch (const std::exception& e) {
    return ffi::Error::Internal(std::string("diffphong z-buffer: ") + e.what());
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffphongZBufferCanvas, ZBufferCanvasImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Attr<bool>("perspective")
                                  .Attr<bool>("cull_backfaces")
                                  .Attr<int32_t>("threads"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffphongZBuffer, ZBufferImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::Buffer<ffi::S32>>()
                                  .Attr<bool>("perspective")
                                  .Attr<bool>("cull_backfaces")
                                  .Attr<int32_t>("threads"));

// The shadow-ray kernel, defined in _visibility.cc and built into this same module.
XLA_FFI_DECLARE_HANDLER_SYMBOL(DiffphongVisibility);

// The Python side: a module whose `zbuffer` attribute is the handler as a PyCapsule, the
// form `jax.ffi.register_ffi_target` takes (and `zbuffer_canvas`, `visibility` alike).
static PyModuleDef zbuffer_module = {PyModuleDef_HEAD_INIT, "_zbuffer",
                                     "The C++ z-buffer of diffphong as an XLA FFI handler capsule.", -1};

PyMODINIT_FUNC PyInit__zbuffer(void) {
  PyObject* module = PyModule_Create(&zbuffer_module);
  if (module == nullptr) return nullptr;
  const std::pair<const char*, void*> handlers[] = {{"zbuffer", reinterpret_cast<void*>(&DiffphongZBuffer)},
                                                    {"zbuffer_canvas", reinterpret_cast<void*>(&DiffphongZBufferCanvas)},
                                                    {"visibility", reinterpret_cast<void*>(&DiffphongVisibility)}};
  for (const auto& [name, handler] : handlers) {
    PyObject* capsule = PyCapsule_New(handler, nullptr, nullptr);
    if (capsule == nullptr || PyModule_AddObject(module, name, capsule) < 0) {
      Py_XDECREF(capsule);
      Py_DECREF(module);
      return nullptr;
    }
  }
  return module;
}
