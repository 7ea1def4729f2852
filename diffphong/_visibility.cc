// Cast shadows on the CPU: an XLA FFI handler that tests, for every shadow ray, whether the
// segment from its origin to a light meets a triangle of the mesh. Behind
// `diffphong.lighting.visibility(backend="compiled")`; `_visibility.py` holds the rule and the
// pure-JAX path, which computes the same test triangle by triangle.
//
// The triangle test is Moller-Trumbore's, written as `_visibility._hits` writes it, operation for
// operation (built with -ffp-contract=off; XLA may still fuse the JAX path's multiply-adds, so a ray
// within rounding of an edge can be answered differently by the two): a ray from o along
// d = light - o hits face f when det = e1.(d x e2) != 0, u = (o - v0).(d x e2) / det >= 0,
// v = d.((o - v0) x e1) / det >= 0, u + v <= 1, and t = e2.((o - v0) x e1) / det lies in
// (t_min, 1), t_min = offset / |d|; face `skip` (the shaded point's own) never counts.
// Which faces a ray is tested against is decided by a grid over the mesh as projected from its
// light (`LightGrid`), or where that does not apply by a bounding volume hierarchy (median splits
// of the centroids along the longest axis); both are padded by 64 ulps of the coordinates' size, past
// the rounding of the test's hit points except for rays nearly in a face's plane.
//
// Inputs:
//   origin   (P, 3)  float32 or float64 (one dtype for the five float inputs); with `lift`, each point's
//                    barycentrics on its face `skip`, from which the kernel computes the lifted origin
//   light    (M, 3)
//   vertices (V, 3)
//   normals  (V, 3)  vertex normals (read with `lift` only)
//   faces    (F, 3)  int32
//   skip     (P,)    int32, the face each ray ignores (-1: none); with `lift`, the point's face
//   flip     (P,)    uint8, with `lift`: 1 where the face is shaded from behind (its normals negated)
//   active   (M, P)  uint8, 0 where the ray need not be cast (the light does not face the point)
//   offset   ()      hits closer than this distance to the origin do not count
// Attributes: lift (bool), threads (int32, 0 = one per core).
// Result: visible (M, P) uint8: 1 where light m reaches point p (and the ray is active), else 0.

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <list>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "_threads.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kLeafSize = 4;
constexpr int64_t kRaysPerTask = 256;
// How far (radians) outside a face's cone from the light a ray's direction must lie for the exact test
// to be skipped: far past the float rounding of the cone's planes (~1e-7) and of the test itself, except
// for rays nearly in the face's plane.
constexpr double kConeMargin = 1e-5;

struct Box {
  double lo[3], hi[3];
};

struct Node {
  Box box;
  int32_t left;   // inner: the left child (the right one is left + 1); leaf: -1
  int32_t first;  // leaf: first index into `order`
  int32_t count;  // leaf: how many
};

template <typename T>
struct Mesh {
  const T* v;
  const int32_t* f;
  int64_t num_faces;
  const T* tri;  // per face: corner 0 and the edges to corners 1 and 2 (b - a, c - a), 9 numbers
  const T* corner(int64_t face, int k) const { return v + 3 * static_cast<int64_t>(f[3 * face + k]); }
};

template <typename T>
struct Bvh {
  std::vector<Node> nodes;
  std::vector<int32_t> order;
};

template <typename T>
Box face_box(const Mesh<T>& mesh, int64_t face) {
  Box b;
  for (int a = 0; a < 3; ++a) {
    b.lo[a] = std::numeric_limits<double>::infinity();
    b.hi[a] = -std::numeric_limits<double>::infinity();
  }
  for (int k = 0; k < 3; ++k) {
    const T* p = mesh.corner(face, k);
    for (int a = 0; a < 3; ++a) {
      b.lo[a] = std::min(b.lo[a], static_cast<double>(p[a]));
      b.hi[a] = std::max(b.hi[a], static_cast<double>(p[a]));
    }
  }
  return b;
}

void grow(Box& into, const Box& b) {
  for (int a = 0; a < 3; ++a) {
    into.lo[a] = std::min(into.lo[a], b.lo[a]);
    into.hi[a] = std::max(into.hi[a], b.hi[a]);
  }
}

Box empty_box() {
  Box b;
  for (int a = 0; a < 3; ++a) {
    b.lo[a] = std::numeric_limits<double>::infinity();
    b.hi[a] = -std::numeric_limits<double>::infinity();
  }
  return b;
}

// Median splits: O(F log F), a few milliseconds for 100k faces. Each face's box and centre travel
// with it (`Item`), so every pass over a node's faces reads contiguous memory. `pad` widens every
// box so that rounding in the triangle test can never accept a hit its box excluded.
struct Item {
  Box box;
  double centre[3];
  int32_t face;
};

template <typename T>
Bvh<T> build(const Mesh<T>& mesh, double pad) {
  Bvh<T> bvh;
  std::vector<Item> items(mesh.num_faces);
  for (int64_t i = 0; i < mesh.num_faces; ++i) {
    Item& it = items[i];
    it.box = face_box(mesh, i);
    for (int a = 0; a < 3; ++a) it.centre[a] = 0.5 * (it.box.lo[a] + it.box.hi[a]);
    it.face = static_cast<int32_t>(i);
  }
  bvh.nodes.reserve(2 * (mesh.num_faces / kLeafSize + 1));
  struct Task {
    int32_t node, first, count;
  };
  bvh.nodes.push_back(Node{});
  std::vector<Task> stack{{0, 0, static_cast<int32_t>(mesh.num_faces)}};
  while (!stack.empty()) {
    const Task task = stack.back();
    stack.pop_back();
    Box box = empty_box(), centres = empty_box();
    for (int32_t i = task.first; i < task.first + task.count; ++i) {
      const Item& it = items[i];
      grow(box, it.box);
      grow(centres, Box{{it.centre[0], it.centre[1], it.centre[2]}, {it.centre[0], it.centre[1], it.centre[2]}});
    }
    for (int a = 0; a < 3; ++a) {
      box.lo[a] -= pad;
      box.hi[a] += pad;
    }
    int axis = 0;
    for (int a = 1; a < 3; ++a) {
      if (centres.hi[a] - centres.lo[a] > centres.hi[axis] - centres.lo[axis]) axis = a;
    }
    bvh.nodes[task.node].box = box;
    if (task.count <= kLeafSize || !(centres.hi[axis] > centres.lo[axis])) {
      bvh.nodes[task.node].left = -1;
      bvh.nodes[task.node].first = task.first;
      bvh.nodes[task.node].count = task.count;
      continue;
    }
    const int32_t half = task.count / 2;
    Item* begin = items.data() + task.first;
    std::nth_element(begin, begin + half, begin + task.count, [axis](const Item& a, const Item& b) {
      return a.centre[axis] < b.centre[axis] || (a.centre[axis] == b.centre[axis] && a.face < b.face);
    });
    const int32_t left = static_cast<int32_t>(bvh.nodes.size());
    bvh.nodes[task.node].left = left;
    bvh.nodes.push_back(Node{});
    bvh.nodes.push_back(Node{});
    stack.push_back({left, task.first, half});
    stack.push_back({left + 1, task.first + half, task.count - half});
  }
  bvh.order.resize(mesh.num_faces);
  for (int64_t i = 0; i < mesh.num_faces; ++i) bvh.order[i] = items[i].face;
  return bvh;
}

// Whether the segment o + t d, t in [0, 1], meets the box (the slab test in double precision;
// the box is padded, so a conservative answer near its faces is harmless).
bool meets(const Box& b, const double o[3], const double inv[3]) {
  double near = 0.0, far = 1.0;
  for (int a = 0; a < 3; ++a) {
    if (std::isinf(inv[a])) {  // the segment is parallel to this slab
      if (o[a] < b.lo[a] || o[a] > b.hi[a]) return false;
      continue;
    }
    double t0 = (b.lo[a] - o[a]) * inv[a], t1 = (b.hi[a] - o[a]) * inv[a];
    if (t0 > t1) std::swap(t0, t1);
    near = std::max(near, t0);
    far = std::min(far, t1);
    if (near > far) return false;
  }
  return true;
}

// The Moller-Trumbore test, operation for operation as `_visibility._hits`, against the face's corner
// and edges (`Mesh::tri`), leaving as soon as the answer is known: u > 1 is implied by v >= 0 and
// u + v <= 1 in floating point too (fl(u + v) >= u when v >= 0), so the answer is `_hits`'.
template <typename T>
inline bool hits(const Mesh<T>& mesh, int64_t face, const T o[3], const T d[3], T t_min) {
  const T* a = mesh.tri + 9 * face;
  const T* e1 = a + 3;
  const T* e2 = a + 6;
  const T p[3] = {d[1] * e2[2] - d[2] * e2[1], d[2] * e2[0] - d[0] * e2[2], d[0] * e2[1] - d[1] * e2[0]};
  const T det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2];
  if (det == T(0)) return false;
  const T s[3] = {o[0] - a[0], o[1] - a[1], o[2] - a[2]};
  const T u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) / det;
  if (!(u >= T(0) && u <= T(1))) return false;
  const T q[3] = {s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]};
  const T v = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) / det;
  if (!(v >= T(0) && u + v <= T(1))) return false;
  const T t = (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) / det;
  return t > t_min && t < T(1);
}

template <typename T>
bool occluded(const Mesh<T>& mesh, const Bvh<T>& bvh, const T o[3], const T l[3], int32_t skip, T offset,
              std::vector<int32_t>& stack) {
  const T d[3] = {l[0] - o[0], l[1] - o[1], l[2] - o[2]};
  const T t_min = offset / std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  const double od[3] = {double(o[0]), double(o[1]), double(o[2])};
  const double inv[3] = {1.0 / double(d[0]), 1.0 / double(d[1]), 1.0 / double(d[2])};
  stack.clear();
  stack.push_back(0);
  while (!stack.empty()) {
    const Node& node = bvh.nodes[stack.back()];
    stack.pop_back();
    if (!meets(node.box, od, inv)) continue;
    if (node.left >= 0) {
      stack.push_back(node.left);
      stack.push_back(node.left + 1);
      continue;
    }
    for (int32_t i = node.first; i < node.first + node.count; ++i) {
      const int32_t face = bvh.order[i];
      if (face != skip && hits(mesh, face, o, d, t_min)) return true;
    }
  }
  return false;
}

int choose_threads(int32_t requested, int64_t rays) {
  int64_t n = requested;
  if (n <= 0) {
    if (rays < 4 * kRaysPerTask) return 1;
    n = std::max(1u, std::thread::hardware_concurrency());
  }
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(n, (rays + kRaysPerTask - 1) / kRaysPerTask)));
}

// The faces as seen from one light: a central projection from the light onto a plane in front of it,
// and a uniform grid over the projected mesh whose cells list the faces whose projected bounding
// boxes (padded well past rounding) meet them. All points of a segment from a point to the light
// project to the point's own projection, and a face in front of the light projects to the triangle of
// its projected corners; so a face that meets the segment lists the point's cell, and the exact test
// runs against that cell's faces only. A cell's faces are listed by their least depth along the
// light's axis, nearest first: a face that meets the segment at t > t_min lies nearer the light than
// the point, so the scan stops at the first face deeper than the point (less a pad past rounding).
// It holds where the whole mesh lies in front of the light (`ok`); elsewhere (a light inside the
// mesh's bounding box, or beside it at a wide angle) the bounding volume hierarchy answers.
struct Entry {
  int32_t face;
  float depth;  // the face's least depth, rounded down
};

struct LightGrid {
  bool ok = false;
  double light[3] = {0, 0, 0}, right[3] = {0, 0, 0}, up[3] = {0, 0, 0}, forward[3] = {0, 0, 0};
  // Column of u: 1 + floor((u - lo[0]) * inv[0]) within the central 99% of the projected vertices,
  // clamped to [1, cols - 2], and 0 or cols - 1 beyond them (row of v likewise): a small dense mesh on
  // a large plane still gets cells its own size, and the points beside it cells of their own.
  double lo[2] = {0, 0}, hi[2] = {0, 0}, inv[2] = {0, 0};
  double box[4] = {0, 0, 0, 0};  // u and v bounds of every face's padded projection
  double pad = 0, depth_pad = 0;
  int64_t cols = 0, rows = 0;
  std::vector<int32_t> start;
  std::vector<Entry> entries;
  // Per face: the unit normals of the three planes through the light and an edge, oriented so that the
  // directions from the light through the face have no negative component (all zero where the light lies
  // in the face's plane): a ray whose direction lies outside them by more than kConeMargin radians cannot
  // meet the face, and its exact test is skipped.
  std::vector<float> cone;

  bool project(const double d[3], double& u, double& v, double& z) const {
    z = d[0] * forward[0] + d[1] * forward[1] + d[2] * forward[2];
    if (!(z > 0)) return false;
    const double w = 1.0 / z;
    u = (d[0] * right[0] + d[1] * right[1] + d[2] * right[2]) * w;
    v = (d[0] * up[0] + d[1] * up[1] + d[2] * up[2]) * w;
    return true;
  }
  // Monotone in x, so a face's box from its low corner's cell to its high corner's holds the cell of
  // every point inside it.
  int64_t cell(double x, int axis) const {
    const int64_t n = axis == 0 ? cols : rows;
    if (!(x >= lo[axis])) return 0;  // NaN too
    const double t = (x - lo[axis]) * inv[axis];
    if (!(t < double(n - 2))) return x > hi[axis] ? n - 1 : n - 2;
    return 1 + static_cast<int64_t>(t);
  }
};

// The value at fraction q of `x` (a copy: nth_element reorders it).
double quantile(std::vector<double> x, double q) {
  const size_t k = std::min(x.size() - 1, static_cast<size_t>(q * double(x.size())));
  std::nth_element(x.begin(), x.begin() + k, x.end());
  return x[k];
}

// The indices 0 .. n - 1 in increasing order of `key` (a least-significant-digit radix sort, 11 bits
// a pass; ties keep index order).
std::vector<int32_t> by_key(const std::vector<uint32_t>& key) {
  const int64_t n = static_cast<int64_t>(key.size());
  std::vector<int32_t> order(n), next(n);
  for (int64_t i = 0; i < n; ++i) order[i] = static_cast<int32_t>(i);
  for (int shift = 0; shift < 32; shift += 11) {
    int64_t count[2049] = {0};
    for (int64_t i = 0; i < n; ++i) ++count[((key[i] >> shift) & 2047) + 1];
    for (int b = 0; b < 2048; ++b) count[b + 1] += count[b];
    for (int64_t i = 0; i < n; ++i) {
      const int32_t k = order[i];
      next[count[(key[k] >> shift) & 2047]++] = k;
    }
    order.swap(next);
  }
  return order;
}

template <typename T>
LightGrid light_grid(const Mesh<T>& mesh, int64_t num_vertices, const T* l) {
  LightGrid g;
  double lo[3], hi[3];
  for (int a = 0; a < 3; ++a) {
    g.light[a] = double(l[a]);
    lo[a] = std::numeric_limits<double>::infinity();
    hi[a] = -std::numeric_limits<double>::infinity();
  }
  for (int64_t i = 0; i < num_vertices; ++i) {
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min(lo[a], double(mesh.v[3 * i + a]));
      hi[a] = std::max(hi[a], double(mesh.v[3 * i + a]));
    }
  }
  double f[3], norm = 0;
  for (int a = 0; a < 3; ++a) {
    f[a] = 0.5 * (lo[a] + hi[a]) - g.light[a];
    norm += f[a] * f[a];
  }
  norm = std::sqrt(norm);
  if (!(norm > 0) || !std::isfinite(norm)) return g;
  for (int a = 0; a < 3; ++a) g.forward[a] = f[a] / norm;
  int least = 0;  // the axis least aligned with forward seeds the frame
  for (int a = 1; a < 3; ++a) {
    if (std::abs(g.forward[a]) < std::abs(g.forward[least])) least = a;
  }
  double seed[3] = {0, 0, 0};
  seed[least] = 1;
  const double* F = g.forward;
  double r[3] = {F[1] * seed[2] - F[2] * seed[1], F[2] * seed[0] - F[0] * seed[2], F[0] * seed[1] - F[1] * seed[0]};
  const double rn = std::sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
  for (int a = 0; a < 3; ++a) g.right[a] = r[a] / rn;
  const double* R = g.right;
  g.up[0] = R[1] * F[2] - R[2] * F[1];
  g.up[1] = R[2] * F[0] - R[0] * F[2];
  g.up[2] = R[0] * F[1] - R[1] * F[0];
  // Every corner well in front of the light, within a field of view the plane can hold.
  struct Projected {
    double u, v, z;
  };
  std::vector<Projected> pv(num_vertices);
  std::vector<double> rel(3 * num_vertices);  // each vertex less the light
  double umin = std::numeric_limits<double>::infinity(), umax = -umin, vmin = umin, vmax = -umin, zmin = umin;
  double zmax = 0;
  for (int64_t i = 0; i < num_vertices; ++i) {
    const double d[3] = {double(mesh.v[3 * i]) - g.light[0], double(mesh.v[3 * i + 1]) - g.light[1],
                         double(mesh.v[3 * i + 2]) - g.light[2]};
    Projected& p = pv[i];
    if (!g.project(d, p.u, p.v, p.z)) return g;
    for (int a = 0; a < 3; ++a) rel[3 * i + a] = d[a];
    zmin = std::min(zmin, p.z);
    zmax = std::max(zmax, p.z);
    umin = std::min(umin, p.u);
    umax = std::max(umax, p.u);
    vmin = std::min(vmin, p.v);
    vmax = std::max(vmax, p.v);
  }
  if (!(zmin > 1e-3 * norm) || !(umax - umin < 100) || !(vmax - vmin < 100)) return g;
  const double eps = std::numeric_limits<T>::epsilon();
  g.pad = 64.0 * eps * (1.0 + std::max({std::abs(umin), std::abs(umax), std::abs(vmin), std::abs(vmax)}));
  g.depth_pad = 64.0 * eps * zmax + std::ldexp(zmax, -22);  // and 4 times a float's rounding of any depth
  g.box[0] = umin - g.pad;
  g.box[1] = umax + g.pad;
  g.box[2] = vmin - g.pad;
  g.box[3] = vmax + g.pad;
  // Each face's padded projected box and least depth (rounded down, less the pad).
  struct FaceBox {
    double lo[2], hi[2];
  };
  std::vector<FaceBox> boxes(mesh.num_faces);
  std::vector<uint32_t> depth(mesh.num_faces);  // a float's bits: positive floats sort as their bits do
  for (int64_t face = 0; face < mesh.num_faces; ++face) {
    const Projected& a = pv[mesh.f[3 * face]];
    const Projected& b = pv[mesh.f[3 * face + 1]];
    const Projected& c = pv[mesh.f[3 * face + 2]];
    FaceBox& box = boxes[face];
    box.lo[0] = std::min({a.u, b.u, c.u}) - g.pad;
    box.hi[0] = std::max({a.u, b.u, c.u}) + g.pad;
    box.lo[1] = std::min({a.v, b.v, c.v}) - g.pad;
    box.hi[1] = std::max({a.v, b.v, c.v}) + g.pad;
    const double z0 = std::min({a.z, b.z, c.z}) - g.depth_pad;  // > 0: every corner is well in front
    const float zf = static_cast<float>(z0);  // below the least depth: the pad exceeds a float's rounding
    std::memcpy(&depth[face], &zf, sizeof zf);
  }
  // Cells about the size of the median face's projected box, over the central 99% of the vertices
  // (both from a sample of at most 4096), at most 4 cells a face.
  const int64_t stride_v = std::max<int64_t>(1, num_vertices / 4096), stride_f = std::max<int64_t>(1, mesh.num_faces / 4096);
  std::vector<double> su, sv, sw, sh;
  for (int64_t i = 0; i < num_vertices; i += stride_v) {
    su.push_back(pv[i].u);
    sv.push_back(pv[i].v);
  }
  for (int64_t face = 0; face < mesh.num_faces; face += stride_f) {
    sw.push_back(boxes[face].hi[0] - boxes[face].lo[0] - 2 * g.pad);
    sh.push_back(boxes[face].hi[1] - boxes[face].lo[1] - 2 * g.pad);
  }
  g.lo[0] = quantile(su, 0.005);
  g.lo[1] = quantile(sv, 0.005);
  g.hi[0] = quantile(su, 0.995);
  g.hi[1] = quantile(sv, 0.995);
  const double span[2] = {g.hi[0] - g.lo[0], g.hi[1] - g.lo[1]};
  const double size[2] = {std::max(quantile(sw, 0.5), 1e-12), std::max(quantile(sh, 0.5), 1e-12)};
  double n[2];
  for (int a = 0; a < 2; ++a) n[a] = std::max(1.0, std::min(4096.0, std::ceil(span[a] / size[a])));
  const double most = 4.0 * double(mesh.num_faces) + 64.0;
  if (n[0] * n[1] > most) {
    const double shrink = std::sqrt(most / (n[0] * n[1]));
    for (double& x : n) x = std::max(1.0, std::floor(x * shrink));
  }
  g.cols = static_cast<int64_t>(n[0]) + 2;  // and the two beyond
  g.rows = static_cast<int64_t>(n[1]) + 2;
  for (int a = 0; a < 2; ++a) g.inv[a] = span[a] > 0 ? n[a] / span[a] : 0.0;
  // Bin each face to the cells its box meets: count, prefix sums, fill in order of depth. A face's
  // cells are counted before any is listed: past a budget of entries (a fan of thin faces across the
  // grid), the BVH answers instead, and no count can overflow.
  struct Span {
    int32_t c0, c1, r0, r1;
  };
  std::vector<Span> spans(mesh.num_faces);
  int64_t total = 0;
  for (int64_t face = 0; face < mesh.num_faces; ++face) {
    const FaceBox& box = boxes[face];
    Span& s = spans[face];
    s.c0 = static_cast<int32_t>(g.cell(box.lo[0], 0));
    s.c1 = static_cast<int32_t>(g.cell(box.hi[0], 0));
    s.r0 = static_cast<int32_t>(g.cell(box.lo[1], 1));
    s.r1 = static_cast<int32_t>(g.cell(box.hi[1], 1));
    total += int64_t(s.c1 - s.c0 + 1) * (s.r1 - s.r0 + 1);
  }
  const int64_t count = g.cols * g.rows;
  if (total > std::min<int64_t>(64 * mesh.num_faces + count, std::numeric_limits<int32_t>::max())) return LightGrid{};
  g.start.assign(count + 1, 0);
  for (const Span& s : spans) {
    for (int64_t j = s.r0; j <= s.r1; ++j) {
      for (int64_t i = s.c0; i <= s.c1; ++i) ++g.start[j * g.cols + i + 1];
    }
  }
  for (int64_t i = 0; i < count; ++i) g.start[i + 1] += g.start[i];
  g.entries.resize(g.start.back());
  g.cone.assign(9 * mesh.num_faces, 0.0f);
  for (int64_t face = 0; face < mesh.num_faces; ++face) {
    const double* e[3] = {&rel[3 * mesh.f[3 * face]], &rel[3 * mesh.f[3 * face + 1]], &rel[3 * mesh.f[3 * face + 2]]};
    double n[3][3], len[3];
    for (int k = 0; k < 3; ++k) {
      const double* x = e[k];
      const double* y = e[(k + 1) % 3];
      n[k][0] = x[1] * y[2] - x[2] * y[1];
      n[k][1] = x[2] * y[0] - x[0] * y[2];
      n[k][2] = x[0] * y[1] - x[1] * y[0];
      len[k] = std::sqrt(n[k][0] * n[k][0] + n[k][1] * n[k][1] + n[k][2] * n[k][2]);
    }
    const double* opposite = e[2];  // n[0] is normal to the plane through the light, corner 0 and corner 1
    const double side = n[0][0] * opposite[0] + n[0][1] * opposite[1] + n[0][2] * opposite[2];
    if (!(std::abs(side) > 0) || !std::isfinite(side) || !(len[0] > 0 && len[1] > 0 && len[2] > 0)) continue;
    float* out = &g.cone[9 * face];
    for (int k = 0; k < 3; ++k) {
      const double scale = (side > 0 ? 1.0 : -1.0) / len[k];
      for (int a = 0; a < 3; ++a) out[3 * k + a] = static_cast<float>(n[k][a] * scale);
    }
  }
  std::vector<int32_t> fill(g.start.begin(), g.start.end() - 1);
  for (const int32_t face : by_key(depth)) {
    const Span& s = spans[face];
    float zf;
    std::memcpy(&zf, &depth[face], sizeof zf);
    for (int64_t j = s.r0; j <= s.r1; ++j) {
      for (int64_t i = s.c0; i <= s.c1; ++i) g.entries[fill[j * g.cols + i]++] = Entry{face, zf};
    }
  }
  g.ok = true;
  return g;
}

// The grids of recent meshes and lights, so that a render or a fit that changes only the material, the
// intensities or the camera builds none again. An entry is matched on the exact bytes of the vertices,
// faces and light it was built from (a copy of the mesh's bytes is kept, shared by its lights' entries;
// a hash only narrows the search), so a hit is the grid those inputs build. At most kCachedGrids
// entries and kCachedBytes in all, the least recently used dropped first: a long study's memory stays flat.
constexpr size_t kCachedGrids = 8;
constexpr size_t kCachedBytes = size_t(64) << 20;

struct CachedGrid {
  uint64_t hash;                                          // of the mesh's bytes
  std::shared_ptr<const std::vector<unsigned char>> mesh;  // vertices' bytes, then faces'
  size_t vertex_bytes;
  double light[3];
  std::shared_ptr<const LightGrid> grid;
  size_t bytes;
};

std::mutex grid_cache_mutex;
std::list<CachedGrid> grid_cache;  // most recently used first

uint64_t hash_bytes(const void* a, size_t na, const void* b, size_t nb) {
  uint64_t h = 1469598103934665603ull;
  for (const auto& [p, n] : {std::pair<const void*, size_t>{a, na}, std::pair<const void*, size_t>{b, nb}}) {
    const unsigned char* c = static_cast<const unsigned char*>(p);
    size_t i = 0;
    for (; i + 8 <= n; i += 8) {
      uint64_t w;
      std::memcpy(&w, c + i, 8);
      h = (h ^ w) * 1099511628211ull;
      h ^= h >> 29;
    }
    for (; i < n; ++i) h = (h ^ c[i]) * 1099511628211ull;
    h ^= n;
  }
  return h;
}

bool same_mesh(const CachedGrid& e, uint64_t hash, const void* v, size_t nv, const void* f, size_t nf) {
  return e.hash == hash && e.vertex_bytes == nv && e.mesh->size() == nv + nf &&
         std::memcmp(e.mesh->data(), v, nv) == 0 && std::memcmp(e.mesh->data() + nv, f, nf) == 0;
}

// The cached grid of this mesh and light (now the most recently used), or null.
std::shared_ptr<const LightGrid> cached_grid(uint64_t hash, const void* v, size_t nv, const void* f, size_t nf,
                                             const double light[3]) {
  std::lock_guard<std::mutex> lock(grid_cache_mutex);
  for (auto it = grid_cache.begin(); it != grid_cache.end(); ++it) {
    if (it->light[0] == light[0] && it->light[1] == light[1] && it->light[2] == light[2] &&
        same_mesh(*it, hash, v, nv, f, nf)) {
      grid_cache.splice(grid_cache.begin(), grid_cache, it);
      return grid_cache.front().grid;
    }
  }
  return nullptr;
}

void cache_grid(uint64_t hash, const void* v, size_t nv, const void* f, size_t nf, const double light[3],
                std::shared_ptr<const LightGrid> grid) {
  const size_t bytes = grid->entries.size() * sizeof(Entry) + grid->start.size() * sizeof(int32_t) +
                       grid->cone.size() * sizeof(float) + nv + nf;
  if (bytes > kCachedBytes / 2) return;
  std::lock_guard<std::mutex> lock(grid_cache_mutex);
  std::shared_ptr<const std::vector<unsigned char>> mesh;
  for (const CachedGrid& e : grid_cache) {
    if (same_mesh(e, hash, v, nv, f, nf)) {
      mesh = e.mesh;
      break;
    }
  }
  if (!mesh) {
    auto copy = std::make_shared<std::vector<unsigned char>>(nv + nf);
    std::memcpy(copy->data(), v, nv);
    std::memcpy(copy->data() + nv, f, nf);
    mesh = std::move(copy);
  }
  grid_cache.push_front(CachedGrid{hash, mesh, nv, {light[0], light[1], light[2]}, std::move(grid), bytes});
  size_t total = 0, kept = 0;
  for (auto it = grid_cache.begin(); it != grid_cache.end();) {
    total += it->bytes;
    if (++kept > kCachedGrids || total > kCachedBytes) {
      it = grid_cache.erase(it);
    } else {
      ++it;
    }
  }
}

// Whether the segment from `o` to the grid's light meets a face of the point's cell (the exact test).
template <typename T>
bool occluded(const Mesh<T>& mesh, const LightGrid& g, const T o[3], const T l[3], int32_t skip, T offset) {
  const double d[3] = {double(o[0]) - g.light[0], double(o[1]) - g.light[1], double(o[2]) - g.light[2]};
  double u, v, z;
  if (!g.project(d, u, v, z)) return false;  // behind the light's plane: every face is in front of it
  if (!(u >= g.box[0] && u <= g.box[1] && v >= g.box[2] && v <= g.box[3])) return false;  // beside every face
  const int64_t c = g.cell(v, 1) * g.cols + g.cell(u, 0);
  const Entry* e = g.entries.data() + g.start[c];
  const Entry* end = g.entries.data() + g.start[c + 1];
  const float df[3] = {float(d[0]), float(d[1]), float(d[2])};
  const float margin = float(kConeMargin * std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]));
  T dir[3], t_min = 0;
  bool ready = false;
  for (; e != end; ++e) {
    if (double(e->depth) > z) break;  // this face and the rest lie beyond the point
    if (e->face == skip) continue;
    const float* n = g.cone.data() + 9 * static_cast<int64_t>(e->face);
    if (n[0] * df[0] + n[1] * df[1] + n[2] * df[2] < -margin || n[3] * df[0] + n[4] * df[1] + n[5] * df[2] < -margin ||
        n[6] * df[0] + n[7] * df[1] + n[8] * df[2] < -margin) {
      continue;  // the ray passes beside the face
    }
    if (!ready) {
      for (int a = 0; a < 3; ++a) dir[a] = l[a] - o[a];
      t_min = offset / std::sqrt(dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]);
      ready = true;
    }
    if (hits(mesh, e->face, o, dir, t_min)) return true;
  }
  return false;
}

// The shadow-ray origin of the point of face `face` at barycentrics `b`, lifted off the face towards its
// vertices' tangent planes (normals negated for a face shaded from behind), operation for operation as
// `_visibility._lifted_origins`: p = b0 v0 + b1 v1 + b2 v2, o = p + sum_k (b_k max(0, (v_k - p).n_k)) n_k.
template <typename T>
const T* lifted_point(const Mesh<T>& mesh, const T* normals, int32_t face, const T* b, bool flip, T o[3]) {
  const T* v[3] = {mesh.corner(face, 0), mesh.corner(face, 1), mesh.corner(face, 2)};
  T p[3];
  for (int c = 0; c < 3; ++c) p[c] = b[0] * v[0][c] + b[1] * v[1][c] + b[2] * v[2][c];
  for (int c = 0; c < 3; ++c) o[c] = p[c];
  for (int k = 0; k < 3; ++k) {
    const T* nk = normals + 3 * static_cast<int64_t>(mesh.f[3 * face + k]);
    const T n[3] = {flip ? -nk[0] : nk[0], flip ? -nk[1] : nk[1], flip ? -nk[2] : nk[2]};
    const T below = (v[k][0] - p[0]) * n[0] + (v[k][1] - p[1]) * n[1] + (v[k][2] - p[2]) * n[2];
    const T lift = b[k] * std::max(below, T(0));
    for (int c = 0; c < 3; ++c) o[c] = o[c] + lift * n[c];
  }
  return o;
}

template <typename T>
ffi::Error visibility(const T* origin, const T* light, const T* vertices, const T* normals, const int32_t* faces,
                      const int32_t* skip, const uint8_t* flip, const uint8_t* active, T offset, uint8_t* out,
                      int64_t num_points, int64_t num_lights, int64_t num_vertices, int64_t num_faces, bool lift,
                      int32_t threads) {
  for (int64_t i = 0; i < 3 * num_faces; ++i) {
    if (faces[i] < 0 || faces[i] >= num_vertices) {
      return ffi::Error::InvalidArgument("diffphong visibility: a face index is outside the vertices");
    }
  }
  if (lift) {
    for (int64_t p = 0; p < num_points; ++p) {
      if (skip[p] < 0 || skip[p] >= num_faces) {
        return ffi::Error::InvalidArgument("diffphong visibility: a point's face is outside the faces");
      }
    }
  }
  std::fill(out, out + num_points * num_lights, uint8_t(0));
  if (num_faces == 0 || num_points == 0) {
    for (int64_t i = 0; i < num_points * num_lights; ++i) out[i] = active[i] ? 1 : 0;
    return ffi::Error::Success();
  }
  std::vector<T> tri(9 * num_faces);
  for (int64_t face = 0; face < num_faces; ++face) {
    const T* a = vertices + 3 * static_cast<int64_t>(faces[3 * face]);
    const T* b = vertices + 3 * static_cast<int64_t>(faces[3 * face + 1]);
    const T* c = vertices + 3 * static_cast<int64_t>(faces[3 * face + 2]);
    T* out = tri.data() + 9 * face;
    for (int k = 0; k < 3; ++k) {
      out[k] = a[k];
      out[3 + k] = b[k] - a[k];
      out[6 + k] = c[k] - a[k];
    }
  }
  const Mesh<T> mesh{vertices, faces, num_faces, tri.data()};
  // Each light's grid: from the cache, or built (one light per thread, a few milliseconds for 100k faces).
  const size_t nv = sizeof(T) * 3 * num_vertices, nf = sizeof(int32_t) * 3 * num_faces;
  const uint64_t hash = hash_bytes(vertices, nv, faces, nf);
  std::vector<std::shared_ptr<const LightGrid>> grids(num_lights);
  std::vector<int64_t> missing;
  for (int64_t m = 0; m < num_lights; ++m) {
    const double l[3] = {double(light[3 * m]), double(light[3 * m + 1]), double(light[3 * m + 2])};
    grids[m] = cached_grid(hash, vertices, nv, faces, nf, l);
    if (!grids[m]) missing.push_back(m);
  }
  std::atomic<size_t> next_light{0};
  const int builders = static_cast<int>(std::min<int64_t>(
      static_cast<int64_t>(missing.size()), choose_threads(threads, num_faces * static_cast<int64_t>(missing.size()))));
  ffi::Error error = diffphong::parallel(std::max(builders, 1), [&](int) {
    for (size_t k; (k = next_light.fetch_add(1)) < missing.size();) {
      grids[missing[k]] = std::make_shared<const LightGrid>(light_grid(mesh, num_vertices, light + 3 * missing[k]));
    }
  }, "diffphong visibility");
  if (error.failure()) return error;
  for (const int64_t m : missing) {
    const double l[3] = {double(light[3 * m]), double(light[3 * m + 1]), double(light[3 * m + 2])};
    if (grids[m]->ok) cache_grid(hash, vertices, nv, faces, nf, l, grids[m]);
  }
  bool need_bvh = false;
  for (const auto& g : grids) need_bvh |= !g->ok;
  Bvh<T> bvh;
  if (need_bvh) {
    double scale = 0.0;
    for (int64_t i = 0; i < 3 * num_vertices; ++i) scale = std::max(scale, std::abs(double(vertices[i])));
    bvh = build(mesh, 64.0 * std::numeric_limits<T>::epsilon() * (scale + 1.0));
  }
  // Point by point, each point's origin lifted once for all its lights.
  const int64_t points_per_task = std::max<int64_t>(1, kRaysPerTask / num_lights);
  std::atomic<int64_t> next{0};
  return diffphong::parallel(choose_threads(threads, num_points * num_lights), [&](int) {
    std::vector<int32_t> stack;
    stack.reserve(128);
    for (;;) {
      const int64_t begin = next.fetch_add(points_per_task);
      if (begin >= num_points) break;
      const int64_t end = std::min(num_points, begin + points_per_task);
      for (int64_t p = begin; p < end; ++p) {
        bool any = false;
        for (int64_t m = 0; m < num_lights; ++m) any |= active[m * num_points + p] != 0;
        if (!any) continue;
        T lifted_origin[3];
        const T* o = lift ? lifted_point(mesh, normals, skip[p], origin + 3 * p, flip[p] != 0, lifted_origin)
                          : origin + 3 * p;
        for (int64_t m = 0; m < num_lights; ++m) {
          const int64_t r = m * num_points + p;
          if (!active[r]) continue;
          const bool blocked = grids[m]->ok ? occluded(mesh, *grids[m], o, light + 3 * m, skip[p], offset)
                                            : occluded(mesh, bvh, o, light + 3 * m, skip[p], offset, stack);
          out[r] = blocked ? 0 : 1;
        }
      }
    }
  }, "diffphong visibility");
}

ffi::Error VisibilityImpl(ffi::AnyBuffer origin, ffi::AnyBuffer light, ffi::AnyBuffer vertices,
                          ffi::AnyBuffer normals, ffi::Buffer<ffi::S32> faces, ffi::Buffer<ffi::S32> skip,
                          ffi::Buffer<ffi::U8> flip, ffi::Buffer<ffi::U8> active, ffi::AnyBuffer offset,
                          ffi::ResultBuffer<ffi::U8> out, bool lift, int32_t threads) {
  const auto o_dims = origin.dimensions(), l_dims = light.dimensions(), v_dims = vertices.dimensions();
  const auto f_dims = faces.dimensions(), s_dims = skip.dimensions(), a_dims = active.dimensions();
  if (o_dims.size() != 2 || o_dims[1] != 3 || l_dims.size() != 2 || l_dims[1] != 3 || v_dims.size() != 2 ||
      v_dims[1] != 3 || f_dims.size() != 2 || f_dims[1] != 3 || s_dims.size() != 1 || s_dims[0] != o_dims[0] ||
      a_dims.size() != 2 || a_dims[0] != l_dims[0] || a_dims[1] != o_dims[0] || offset.dimensions().size() != 0 ||
      normals.dimensions().size() != 2 || normals.dimensions()[0] != v_dims[0] || normals.dimensions()[1] != 3 ||
      flip.dimensions().size() != 1 || flip.dimensions()[0] != o_dims[0]) {
    return ffi::Error::InvalidArgument(
        "diffphong visibility: expected origin or barycentrics (P, 3), light (M, 3), vertices and normals (V, 3),"
        " faces (F, 3), skip (P,), flip (P,), active (M, P), offset ()");
  }
  const auto dtype = origin.element_type();
  if (light.element_type() != dtype || vertices.element_type() != dtype || offset.element_type() != dtype ||
      normals.element_type() != dtype) {
    return ffi::Error::InvalidArgument(
        "diffphong visibility: origin, light, vertices, normals and offset must share one dtype");
  }
  const int64_t P = o_dims[0], M = l_dims[0], V = v_dims[0], F = f_dims[0];
  if (F > std::numeric_limits<int32_t>::max() / 2) {
    return ffi::Error::InvalidArgument("diffphong visibility: too many faces for int32 ids");
  }
  try {
    if (dtype == ffi::DataType::F32) {
      return visibility<float>(origin.typed_data<float>(), light.typed_data<float>(), vertices.typed_data<float>(),
                               normals.typed_data<float>(), faces.typed_data(), skip.typed_data(), flip.typed_data(),
                               active.typed_data(), *offset.typed_data<float>(), out->typed_data(), P, M, V, F, lift,
                               threads);
    }
    if (dtype == ffi::DataType::F64) {
      return visibility<double>(origin.typed_data<double>(), light.typed_data<double>(),
                                vertices.typed_data<double>(), normals.typed_data<double>(), faces.typed_data(),
                                skip.typed_data(), flip.typed_data(), active.typed_data(),
                                *offset.typed_data<double>(), out->typed_data(), P, M, V, F, lift, threads);
    }
  } catch (const std::bad_alloc&) {
    return ffi::Error(ffi::ErrorCode::kResourceExhausted, "diffphong visibility: out of memory");
  } catch (const std::exception& e) {
    return ffi::Error::Internal(std::string("diffphong visibility: ") + e.what());
  }
  return ffi::Error::InvalidArgument("diffphong visibility: coordinates must be float32 or float64");
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(DiffphongVisibility, VisibilityImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::U8>>()
                                  .Arg<ffi::Buffer<ffi::U8>>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::Buffer<ffi::U8>>()
                                  .Attr<bool>("lift")
                                  .Attr<int32_t>("threads"));
