// The CPU z-buffer behind `rasterize(backend="compiled")`: an XLA FFI handler that maps
// per-vertex screen coordinates (x, y, w) and faces to the visible face id of every pixel
// centre. It repeats the arithmetic of the JAX path in `_raster.py` operation for operation,
// in the vertices' own precision, rounding each one as written: build it with
// -ffp-contract=off so that no multiply-add becomes an FMA. (XLA does fuse them, so the two
// paths can differ where rounding decides: a centre within an ulp of an edge, a depth tie.)
//
// Inputs (leading batch axes `...` are shared by all, as vmap's "broadcast_all" makes them):
//   x, y, w  (..., V)     float32 or float64, one dtype for all four
//   faces    (..., F, 3)  int32 vertex indices
//   near     (...)        the camera's near distance
// Attributes: perspective (bool), cull_backfaces (bool), threads (int32, 0 = one per core).
// Result: face_id (..., H, W) int32, -1 on the background.

#include <Python.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <limits>
#include <new>
#include <string>
#include <system_error>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Rows are dealt to threads in bands of this many, round robin: a mesh in the middle of the
// image then keeps every thread busy, and a thread's rows stay contiguous in memory.
constexpr int64_t kBandRows = 8;

template <typename T>
struct Triangle {
  T ax[3], ay[3], dx[3], dy[3], sigma[3], w[3];
  bool top_left[3];
  int32_t j0, j1;
};

template <typename T>
T sign(T v) {
  if (std::isnan(v)) return v;
  return v > 0 ? T(1) : (v < 0 ? T(-1) : T(0));
}

// First and last pixel index whose centre lies in [lo, hi], as `pixel_range` in _raster.py.
template <typename T>
void pixel_range(T lo, T hi, int64_t n, int32_t* first, int32_t* last) {
  const T top = static_cast<T>(n);
  const T a = std::ceil(std::min(std::max(lo - T(0.5), T(-1)), top));
  const T b = std::floor(std::min(std::max(hi - T(0.5), T(-1)), top));
  *first = std::max<int32_t>(static_cast<int32_t>(a), 0);
  *last = std::min<int32_t>(static_cast<int32_t>(b), static_cast<int32_t>(n - 1));
}

// Edge setup of face f as `_edge_setup`/`_face_boxes`. Returns false where the face covers
// nothing (culled, degenerate or not finite); then only rows/cols are meaningful (empty).
template <typename T>
bool setup_face(const T* x, const T* y, const T* w, const int32_t* tri, T near, bool cull,
                int64_t width, int64_t height, Triangle<T>* t, int32_t* i0, int32_t* i1) {
  T vx[3], vy[3];
  for (int k = 0; k < 3; ++k) {
    vx[k] = x[tri[k]];
    vy[k] = y[tri[k]];
    t->w[k] = w[tri[k]];
  }
  *i0 = 1;
  *i1 = 0;
  const T area2 = (vx[1] - vx[0]) * (vy[2] - vy[0]) - (vx[2] - vx[0]) * (vy[1] - vy[0]);
  bool valid = t->w[0] > near && t->w[1] > near && t->w[2] > near && area2 != 0 && std::isfinite(area2);
  if (cull) valid = valid && area2 < 0;
  if (!valid) return false;
  const T s = sign(area2);
  for (int k = 0; k < 3; ++k) {
    const int n = (k + 1) % 3;
    const bool swap = vx[n] < vx[k] || (vx[n] == vx[k] && vy[n] < vy[k]);
    t->ax[k] = swap ? vx[n] : vx[k];
    t->ay[k] = swap ? vy[n] : vy[k];
    t->dx[k] = swap ? vx[k] - vx[n] : vx[n] - vx[k];
    t->dy[k] = swap ? vy[k] - vy[n] : vy[n] - vy[k];
    t->sigma[k] = (swap ? T(-1) : T(1)) * s;
    const T sdy = t->sigma[k] * t->dy[k], sdx = t->sigma[k] * t->dx[k];
    t->top_left[k] = sdy > 0 || (sdy == 0 && sdx < 0);
  }
  const T xlo = std::min({vx[0], vx[1], vx[2]}), xhi = std::max({vx[0], vx[1], vx[2]});
  const T ylo = std::min({vy[0], vy[1], vy[2]}), yhi = std::max({vy[0], vy[1], vy[2]});
  pixel_range(xlo, xhi, width, &t->j0, &t->j1);
  pixel_range(ylo, yhi, height, i0, i1);
  return true;
}

// Row i of face f into the z-buffer. Along a row each edge function is monotone in the
// column (rounding is monotone), so the covered columns are one run: stop after it.
template <typename T>
void raster_row(const Triangle<T>& t, int32_t f, int64_t i, int64_t width, bool perspective, T* zbuf,
                int32_t* ids) {
  const T py = static_cast<T>(i) + T(0.5);
  T row[3];
  for (int k = 0; k < 3; ++k) row[k] = t.dx[k] * (py - t.ay[k]);
  bool seen = false;
  for (int64_t j = t.j0; j <= t.j1; ++j) {
    const T px = static_cast<T>(j) + T(0.5);
    T val[3];
    bool inside = true;
    for (int k = 0; k < 3; ++k) {
      val[k] = t.sigma[k] * (row[k] - t.dy[k] * (px - t.ax[k]));
      inside = inside && (val[k] > 0 || (val[k] == 0 && t.top_left[k]));
    }
    if (!inside) {
      if (seen) break;
      continue;
    }
    seen = true;
    // The weight of vertex k is the edge function of the opposite edge, (k + 1) % 3.
    const T l0 = val[1], l1 = val[2], l2 = val[0];
    const T total = (l0 + l1) + l2;
    const T b0 = l0 / total, b1 = l1 / total, b2 = l2 / total;
    const T depth = perspective ? T(1) / ((b0 / t.w[0] + b1 / t.w[1]) + b2 / t.w[2])
                                : (b0 * t.w[0] + b1 * t.w[1]) + b2 * t.w[2];
    // Faces arrive in increasing id, so strict < gives ties to the smaller id.
    const int64_t p = i * width + j;
    if (depth < zbuf[p]) {
      zbuf[p] = depth;
      ids[p] = f;
    }
  }
}

// Runs work(0) .. work(n - 1) on n threads; a thread that cannot be started runs inline,
// which changes nothing in the result since each index owns disjoint output.
template <typename Fn>
void parallel(int n, const Fn& work) {
  std::vector<std::thread> pool;
  std::vector<int> inline_ids;
  for (int t = 1; t < n; ++t) {
    try {
      pool.emplace_back(work, t);
    } catch (const std::system_error&) {
      inline_ids.push_back(t);
    }
  }
  work(0);
  for (int t : inline_ids) work(t);
  for (auto& th : pool) th.join();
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
                   bool perspective, bool cull, int32_t threads) {
  const int nthreads = choose_threads(threads, height, width, num_faces);
  std::vector<Triangle<T>> tris;
  std::vector<int32_t> rows0, rows1;
  std::vector<T> zbuf;
  try {
    tris.resize(num_faces);
    rows0.resize(num_faces);
    rows1.resize(num_faces);
    zbuf.resize(height * width);
  } catch (const std::bad_alloc&) {
    return ffi::Error(ffi::ErrorCode::kResourceExhausted, "diffphong z-buffer: out of memory");
  }
  const int64_t num_pixels = height * width;
  const int64_t num_bands = (height + kBandRows - 1) / kBandRows;
  for (int64_t b = 0; b < batch; ++b) {
    const T* xb = x + b * num_vertices;
    const T* yb = y + b * num_vertices;
    const T* wb = w + b * num_vertices;
    const int32_t* fb = faces + b * num_faces * 3;
    int32_t* ids = out + b * num_pixels;
    std::atomic<int64_t> bad_face{-1};
    parallel(nthreads, [&](int t) {
      const int64_t lo = num_faces * t / nthreads, hi = num_faces * (t + 1) / nthreads;
      for (int64_t f = lo; f < hi; ++f) {
        const int32_t* tri = fb + 3 * f;
        if (tri[0] < 0 || tri[0] >= num_vertices || tri[1] < 0 || tri[1] >= num_vertices || tri[2] < 0 ||
            tri[2] >= num_vertices) {
          bad_face.store(f);
          rows0[f] = 1;
          rows1[f] = 0;
          continue;
        }
        setup_face(xb, yb, wb, tri, near[b], cull, width, height, &tris[f], &rows0[f], &rows1[f]);
      }
    });
    if (bad_face.load() >= 0) {
      return ffi::Error::InvalidArgument("diffphong z-buffer: face " + std::to_string(bad_face.load()) +
                                         " has a vertex index outside 0.." + std::to_string(num_vertices - 1));
    }
    parallel(nthreads, [&](int t) {
      for (int64_t band = t; band < num_bands; band += nthreads) {
        const int64_t r0 = band * kBandRows, r1 = std::min(height, r0 + kBandRows);
        std::fill(zbuf.begin() + r0 * width, zbuf.begin() + r1 * width, std::numeric_limits<T>::infinity());
        std::fill(ids + r0 * width, ids + r1 * width, -1);
      }
      for (int64_t f = 0; f < num_faces; ++f) {
        const int64_t i0 = rows0[f], i1 = rows1[f];
        if (i0 > i1) continue;
        // The first of this thread's bands at or after the face's first row.
        int64_t band = i0 / kBandRows;
        band += ((t - band) % nthreads + nthreads) % nthreads;
        for (; band * kBandRows <= i1; band += nthreads) {
          const int64_t r0 = std::max(i0, band * kBandRows), r1 = std::min(i1, band * kBandRows + kBandRows - 1);
          for (int64_t i = r0; i <= r1; ++i)
            raster_row(tris[f], static_cast<int32_t>(f), i, width, perspective, zbuf.data(), ids);
        }
      }
    });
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
  int32_t* ids = out->typed_data();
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
  return ffi::Error::InvalidArgument("diffphong z-buffer: coordinates must be float32 or float64");
}

}  // namespace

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

// The Python side: a module whose `zbuffer` attribute is the handler as a PyCapsule, the
// form `jax.ffi.register_ffi_target` takes.
static PyModuleDef zbuffer_module = {PyModuleDef_HEAD_INIT, "_zbuffer",
                                     "The C++ z-buffer of diffphong as an XLA FFI handler capsule.", -1};

PyMODINIT_FUNC PyInit__zbuffer(void) {
  PyObject* module = PyModule_Create(&zbuffer_module);
  if (module == nullptr) return nullptr;
  PyObject* capsule = PyCapsule_New(reinterpret_cast<void*>(&DiffphongZBuffer), nullptr, nullptr);
  if (capsule == nullptr || PyModule_AddObject(module, "zbuffer", capsule) < 0) {
    Py_XDECREF(capsule);
    Py_DECREF(module);
    return nullptr;
  }
  return module;
}
