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
#include <limits>
#include <string>
#include <vector>

#include "_threads.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kLeafSize = 4;
constexpr int64_t kRaysPerTask = 256;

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

// The Moller-Trumbore test, operation for operation as `_visibility._hits`.
template <typename T>
bool hits(const Mesh<T>& mesh, int64_t face, const T o[3], const T d[3], T t_min) {
  const T* a = mesh.corner(face, 0);
  const T* b = mesh.corner(face, 1);
  const T* c = mesh.corner(face, 2);
  const T e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
  const T e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
  const T p[3] = {d[1] * e2[2] - d[2] * e2[1], d[2] * e2[0] - d[0] * e2[2], d[0] * e2[1] - d[1] * e2[0]};
  const T det = e1[0] * p[0] + e1[1] * p[1] + e1[2] * p[2];
  if (det == T(0)) return false;
  const T s[3] = {o[0] - a[0], o[1] - a[1], o[2] - a[2]};
  const T q[3] = {s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]};
  const T u = (s[0] * p[0] + s[1] * p[1] + s[2] * p[2]) / det;
  const T v = (d[0] * q[0] + d[1] * q[1] + d[2] * q[2]) / det;
  const T t = (e2[0] * q[0] + e2[1] * q[1] + e2[2] * q[2]) / det;
  return u >= T(0) && v >= T(0) && u + v <= T(1) && t > t_min && t < T(1);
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
// and a grid over the projected mesh whose cells list the faces whose projected bounding boxes
// (padded well past rounding) meet them. All points of a segment from a point to the light project
// to the point's own projection, and a face in front of the light projects to the triangle of its
// projected corners; so a face that meets the segment lists the point's cell, and the exact test
// runs against that cell's faces only. It holds where the whole mesh lies in front of the light
// (`ok`); elsewhere (a light inside the mesh's bounding box, or beside it at a wide angle) the
// bounding volume hierarchy answers.
struct LightGrid {
  bool ok = false;
  double light[3], right[3], up[3], forward[3];
  // Cell boundaries along u and v at quantiles of the projected vertices, so that a small dense mesh
  // on a large plane still gets cells its own size; column i holds [ub[i], ub[i + 1]).
  std::vector<double> ub, vb;
  double pad = 0;
  int64_t cells = 0;  // per side
  std::vector<int32_t> start, faces;

  bool project(const double d[3], double& u, double& v, double& z) const {
    z = d[0] * forward[0] + d[1] * forward[1] + d[2] * forward[2];
    if (!(z > 0)) return false;
    u = (d[0] * right[0] + d[1] * right[1] + d[2] * right[2]) / z;
    v = (d[0] * up[0] + d[1] * up[1] + d[2] * up[2]) / z;
    return true;
  }
  // The column (or row) of x, clamped to the grid: monotone in x, so a face's box from its low corner's
  // cell to its high corner's holds the cell of every point inside it.
  int64_t cell(double x, const std::vector<double>& bounds) const {
    const auto at = std::upper_bound(bounds.begin() + 1, bounds.end() - 1, x);
    return static_cast<int64_t>(at - (bounds.begin() + 1));
  }
};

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
  std::vector<double> uv(2 * num_vertices);
  double umin = std::numeric_limits<double>::infinity(), umax = -umin, vmin = umin, vmax = -umin, zmin = umin;
  for (int64_t i = 0; i < num_vertices; ++i) {
    const double d[3] = {double(mesh.v[3 * i]) - g.light[0], double(mesh.v[3 * i + 1]) - g.light[1],
                         double(mesh.v[3 * i + 2]) - g.light[2]};
    double z;
    if (!g.project(d, uv[2 * i], uv[2 * i + 1], z)) return g;
    zmin = std::min(zmin, z);
    umin = std::min(umin, uv[2 * i]);
    umax = std::max(umax, uv[2 * i]);
    vmin = std::min(vmin, uv[2 * i + 1]);
    vmax = std::max(vmax, uv[2 * i + 1]);
  }
  if (!(zmin > 1e-3 * norm) || !(umax - umin < 100) || !(vmax - vmin < 100)) return g;
  g.pad = 64.0 * std::numeric_limits<T>::epsilon() * (1.0 + std::max({std::abs(umin), std::abs(umax), std::abs(vmin),
                                                                        std::abs(vmax)}));
  g.cells = std::max<int64_t>(8, std::min<int64_t>(2048, static_cast<int64_t>(1.0 * std::sqrt(double(mesh.num_faces)))));
  for (int axis = 0; axis < 2; ++axis) {
    std::vector<double> x(num_vertices);
    for (int64_t i = 0; i < num_vertices; ++i) x[i] = uv[2 * i + axis];
    std::sort(x.begin(), x.end());
    std::vector<double>& bounds = axis == 0 ? g.ub : g.vb;
    bounds.resize(g.cells + 1);
    for (int64_t k = 0; k <= g.cells; ++k) bounds[k] = x[std::min<int64_t>(num_vertices - 1, k * num_vertices / g.cells)];
    bounds.front() -= g.pad;
    bounds.back() += g.pad;
  }
  // Bin each face to the cells its padded projected box meets: count, prefix sums, fill in face order.
  std::vector<int64_t> box(4 * mesh.num_faces);
  // A face's cells are counted before any is listed: past a budget of entries (a fan of thin faces
  // across the grid), the BVH answers instead, and no count can overflow.
  int64_t total = 0;
  for (int64_t face = 0; face < mesh.num_faces; ++face) {
    double a0 = std::numeric_limits<double>::infinity(), a1 = -a0, b0 = a0, b1 = -a0;
    for (int k = 0; k < 3; ++k) {
      const int64_t i = mesh.f[3 * face + k];
      a0 = std::min(a0, uv[2 * i]);
      a1 = std::max(a1, uv[2 * i]);
      b0 = std::min(b0, uv[2 * i + 1]);
      b1 = std::max(b1, uv[2 * i + 1]);
    }
    int64_t* c = &box[4 * face];
    c[0] = g.cell(a0 - g.pad, g.ub);
    c[1] = g.cell(a1 + g.pad, g.ub);
    c[2] = g.cell(b0 - g.pad, g.vb);
    c[3] = g.cell(b1 + g.pad, g.vb);
    total += (c[1] - c[0] + 1) * (c[3] - c[2] + 1);
  }
  if (total > std::min<int64_t>(64 * mesh.num_faces + g.cells * g.cells, std::numeric_limits<int32_t>::max())) {
    return LightGrid{};
  }
  g.start.assign(g.cells * g.cells + 1, 0);
  for (int64_t face = 0; face < mesh.num_faces; ++face) {
    const int64_t* c = &box[4 * face];
    for (int64_t j = c[2]; j <= c[3]; ++j) {
      for (int64_t i = c[0]; i <= c[1]; ++i) ++g.start[j * g.cells + i + 1];
    }
  }
  for (int64_t i = 0; i < g.cells * g.cells; ++i) g.start[i + 1] += g.start[i];
  g.faces.resize(g.start.back());
  std::vector<int32_t> fill(g.start.begin(), g.start.end() - 1);
  for (int64_t face = 0; face < mesh.num_faces; ++face) {
    const int64_t* c = &box[4 * face];
    for (int64_t j = c[2]; j <= c[3]; ++j) {
      for (int64_t i = c[0]; i <= c[1]; ++i) g.faces[fill[j * g.cells + i]++] = static_cast<int32_t>(face);
    }
  }
  g.ok = true;
  return g;
}

// Whether the segment from `o` to the grid's light meets a face of the point's cell (the exact test).
template <typename T>
bool occluded(const Mesh<T>& mesh, const LightGrid& g, const T o[3], const T l[3], int32_t skip, T offset) {
  const double d[3] = {double(o[0]) - g.light[0], double(o[1]) - g.light[1], double(o[2]) - g.light[2]};
  double u, v, z;
  if (!g.project(d, u, v, z)) return false;  // behind the light's plane: every face is in front of it
  if (u < g.ub.front() || u > g.ub.back() || v < g.vb.front() || v > g.vb.back()) {
    return false;  // outside every face's projection
  }
  const int64_t c = g.cell(v, g.vb) * g.cells + g.cell(u, g.ub);
  const T dir[3] = {l[0] - o[0], l[1] - o[1], l[2] - o[2]};
  const T t_min = offset / std::sqrt(dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]);
  for (int32_t k = g.start[c]; k < g.start[c + 1]; ++k) {
    const int32_t face = g.faces[k];
    if (face != skip && hits(mesh, face, o, dir, t_min)) return true;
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
  const Mesh<T> mesh{vertices, faces, num_faces};
  std::vector<LightGrid> grids(num_lights);
  std::atomic<int64_t> next_light{0};
  // One light's grid per thread (each is a few milliseconds for 100k faces).
  const int builders = static_cast<int>(std::min<int64_t>(num_lights, choose_threads(threads, num_faces * num_lights)));
  ffi::Error error = diffphong::parallel(builders, [&](int) {
    for (int64_t m; (m = next_light.fetch_add(1)) < num_lights;) grids[m] = light_grid(mesh, num_vertices, light + 3 * m);
  }, "diffphong visibility");
  if (error.failure()) return error;
  bool need_bvh = false;
  for (const LightGrid& g : grids) need_bvh |= !g.ok;
  Bvh<T> bvh;
  if (need_bvh) {
    double scale = 0.0;
    for (int64_t i = 0; i < 3 * num_vertices; ++i) scale = std::max(scale, std::abs(double(vertices[i])));
    bvh = build(mesh, 64.0 * std::numeric_limits<T>::epsilon() * (scale + 1.0));
  }
  const int64_t rays = num_points * num_lights;
  std::atomic<int64_t> next{0};
  return diffphong::parallel(choose_threads(threads, rays), [&](int) {
    std::vector<int32_t> stack;
    stack.reserve(128);
    for (;;) {
      const int64_t begin = next.fetch_add(kRaysPerTask);
      if (begin >= rays) break;
      const int64_t end = std::min(rays, begin + kRaysPerTask);
      for (int64_t r = begin; r < end; ++r) {
        if (!active[r]) continue;
        const int64_t m = r / num_points, p = r % num_points;
        T lifted_origin[3];
        const T* o = lift ? lifted_point(mesh, normals, skip[p], origin + 3 * p, flip[p] != 0, lifted_origin)
                          : origin + 3 * p;
        const bool blocked = grids[m].ok ? occluded(mesh, grids[m], o, light + 3 * m, skip[p], offset)
                                         : occluded(mesh, bvh, o, light + 3 * m, skip[p], offset, stack);
        out[r] = blocked ? 0 : 1;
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
