// Mesh export (hvr mesh / ExportMesh): the PairOF occupancy on a grid over the bone boxes,
// OpenVDB's volume-to-mesh at the level, per-vertex colour from M_albedo, then glTF/PLY/OBJ
// encoding and the closedness and distance checks the tests use. Why one file of ~430 lines: the
// extraction and its encoders share the ExtractedMesh layout and nothing else uses them.
#include "core/render/mesh_export.h"

#include <openvdb/openvdb.h>
#include <openvdb/tools/VolumeToMesh.h>
#include <tbb/enumerable_thread_specific.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <limits>
#include <map>
#include <mutex>
#include <sstream>
#include <unordered_map>

#include "core/formats/tinygltf.h"

#include "core/base/error.h"
#include "core/base/timing.h"
#include "core/render/neural_render.h"
#include "kernels/gemm.h"
#include "kernels/pairof.h"
#include "kernels/shading.h"

namespace hvr {

namespace {

using Clock = std::chrono::steady_clock;

// The network's code values are sRGB-encoded (docs/rendering.md); glTF's COLOR_0 is linear.
float srgbToLinear(float c) {
  c = std::clamp(c, 0.f, 1.f);
  return c <= 0.04045f ? c / 12.92f : std::pow((c + 0.055f) / 1.055f, 2.4f);
}

}  // namespace

ExtractedMesh extractLevelSet(const FieldFn& field, const Eigen::Vector3f& lo0,
                              const Eigen::Vector3f& hi0, int resolution, float level,
                              const std::function<bool()>& cancelled) {
  if (resolution < 4 || resolution > 1024)
    fail("mesh resolution: expected 4..1024 voxels along the longest axis, got ", resolution);
  if (!(lo0.array() < hi0.array()).all() || !lo0.allFinite() || !hi0.allFinite())
    fail("mesh bounds are empty or not finite");
  static std::once_flag vdbInit;
  std::call_once(vdbInit, [] { openvdb::initialize(); });
  ExtractedMesh m;
  const float voxel = (hi0 - lo0).maxCoeff() / float(resolution);
  // one voxel of padding on every side
  const Eigen::Vector3f lo = lo0 - Eigen::Vector3f::Constant(voxel);
  int n[3];
  for (int d = 0; d < 3; ++d) n[d] = int(std::ceil((hi0[d] + voxel - lo[d]) / voxel)) + 1;
  std::copy(n, n + 3, m.grid);
  m.voxel = voxel;
  // The field, one z-slice per task (values in a dense array, x fastest).
  auto t0 = Clock::now();
  const int64_t slice = int64_t(n[0]) * n[1];
  std::vector<float> val(size_t(slice * n[2]));
  tbb::enumerable_thread_specific<std::vector<float>> pts;
  std::atomic<bool> stop{false};
  tbb::parallel_for(0, n[2], [&](int k) {
    if (stop.load(std::memory_order_relaxed) || (cancelled && cancelled())) {
      stop = true;
      return;
    }
    std::vector<float>& x = pts.local();
    x.resize(size_t(3 * slice));
    for (int j = 0; j < n[1]; ++j)
      for (int i = 0; i < n[0]; ++i) {
        float* p = &x[size_t(3 * (int64_t(j) * n[0] + i))];
        p[0] = lo.x() + voxel * float(i);
        p[1] = lo.y() + voxel * float(j);
        p[2] = lo.z() + voxel * float(k);
      }
    field(x.data(), slice, &val[size_t(slice * k)]);
  });
  m.evaluated = slice * n[2];
  m.fieldMs = msSince(t0);
  if (stop) {
    m.cancelled = true;
    return m;
  }
  // OpenVDB's convention: negative inside, the surface at 0.
  t0 = Clock::now();
  openvdb::FloatGrid::Ptr grid = openvdb::FloatGrid::create(1.f);
  {
    auto acc = grid->getAccessor();
    for (int k = 0; k < n[2]; ++k)
      for (int j = 0; j < n[1]; ++j)
        for (int i = 0; i < n[0]; ++i) {
          const float v = val[size_t(slice * k + int64_t(j) * n[0] + i)];
          if (!std::isfinite(v))
            fail("mesh field: not finite at grid point (", i, ", ", j, ", ", k, ")");
          acc.setValue(openvdb::Coord(i, j, k), level - v);
        }
  }
  openvdb::math::Transform::Ptr xf = openvdb::math::Transform::createLinearTransform(double(voxel));
  xf->postTranslate(openvdb::Vec3d(lo.x(), lo.y(), lo.z()));
  grid->setTransform(xf);
  std::vector<openvdb::Vec3s> points;
  std::vector<openvdb::Vec3I> tris;
  std::vector<openvdb::Vec4I> quads;
  openvdb::tools::volumeToMesh(*grid, points, tris, quads, 0.0, 0.0);
  m.V.resize(Eigen::Index(points.size()), 3);
  for (size_t i = 0; i < points.size(); ++i)
    for (int d = 0; d < 3; ++d) m.V(Eigen::Index(i), d) = points[i][d];
  m.F.resize(Eigen::Index(tris.size() + 2 * quads.size()), 3);
  Eigen::Index f = 0;
  for (const auto& t : tris) m.F.row(f++) << int(t[0]), int(t[1]), int(t[2]);
  for (const auto& q : quads) {
    m.F.row(f++) << int(q[0]), int(q[1]), int(q[2]);
    m.F.row(f++) << int(q[0]), int(q[2]), int(q[3]);
  }
  // Counter-clockwise from outside: the enclosed volume is positive.
  if (enclosedVolume(m) < 0) m.F.col(1).swap(m.F.col(2));
  m.extractMs = msSince(t0);
  return m;
}

ExtractedMesh avatarMesh(const Avatar& a, const FrameState& fs, const MeshExportOptions& opt) {
  if (!(opt.level > 0.f && opt.level < 1.f))
    fail("mesh level: expected an occupancy in (0, 1), got ", opt.level);
  // The union of the bone boxes (frame N): the occupancy is exactly 0 outside them.
  Eigen::Vector3f lo = Eigen::Vector3f::Constant(std::numeric_limits<float>::infinity()), hi = -lo;
  for (const kern::BoneFrame& b : fs.pairof.bones)
    for (int c = 0; c < 8; ++c) {
      const Eigen::Vector3f s((c & 1) ? 1.f : -1.f, (c & 2) ? 1.f : -1.f, (c & 4) ? 1.f : -1.f);
      const Eigen::Vector3f p = b.J + b.R * (b.c + s.cwiseProduct(b.half));
      lo = lo.cwiseMin(p);
      hi = hi.cwiseMax(p);
    }
  const kern::GemmConfig gemm = resolveGemm(a, Sampling::Reference, PrecisionRequest::F32);
  tbb::enumerable_thread_specific<kern::PairOFScratch> scratch;
  tbb::enumerable_thread_specific<std::vector<float>> softs;
  auto occupancy = [&](const float* x, int64_t n, float* out) {
    const kern::GemmScope scope(gemm);
    kern::PairOFScratch& s = scratch.local();
    std::vector<float>& soft = softs.local();
    constexpr int64_t kBatch = 4096;
    soft.resize(size_t(16 * kBatch));
    for (int64_t b = 0; b < n; b += kBatch) {
      const int m = int(std::min(kBatch, n - b));
      kern::pairofBatch(a.pairof, fs.pairof, x + 3 * b, m, out + b, soft.data(), nullptr, s,
                        nullptr);
    }
  };
  ExtractedMesh m = extractLevelSet(occupancy, lo, hi, opt.resolution, opt.level, opt.cancelled);
  if (m.cancelled) return m;
  if (opt.colour && m.V.rows() > 0) {
    // M_albedo at the vertices (frame N); the directed occupancy input only feeds the illumination.
    auto t0 = Clock::now();
    m.albedo.resize(m.V.rows(), 3);
    const int64_t nv = m.V.rows();
    constexpr int64_t kBatch = 2048;
    tbb::enumerable_thread_specific<kern::SelfScratch> selfScratch;
    tbb::parallel_for(int64_t(0), (nv + kBatch - 1) / kBatch, [&](int64_t bi) {
      const kern::GemmScope scope(gemm);
      const int64_t b = bi * kBatch, cnt = std::min(kBatch, nv - b);
      std::vector<float> D(size_t(16 * cnt), 0.f), ill(static_cast<size_t>(cnt)),
          alb(static_cast<size_t>(3 * cnt));
      double macs = 0;
      kern::shadeBatch(a.self, fs.self, fs.grid, m.V.data() + 3 * b, D.data(), int(cnt), alb.data(),
                       ill.data(), selfScratch.local(), &macs);
      for (int64_t i = 0; i < cnt; ++i)
        for (int c = 0; c < 3; ++c) m.albedo(b + i, c) = alb[size_t(3 * i + c)];
    });
    m.colourMs = msSince(t0);
  }
  m.V /= a.cfg.scale;  // dm -> metres
  m.voxel /= a.cfg.scale;
  return m;
}

void mirrorMesh(ExtractedMesh* m) {
  m->V.col(0) *= -1.f;
  m->F.col(1).swap(m->F.col(2));
}

std::string encodeGlb(const ExtractedMesh& m) {
  tinygltf::Model model;
  tinygltf::Buffer buf;
  const size_t nv = size_t(m.V.rows()), nf = size_t(m.F.rows());
  const bool colour = m.albedo.rows() == m.V.rows() && nv > 0;
  auto append = [&](const void* p, size_t bytes) {
    const size_t off = buf.data.size();
    buf.data.resize(off + (bytes + 3) / 4 * 4, 0);
    std::memcpy(buf.data.data() + off, p, bytes);
    return off;
  };
  std::vector<float> col;
  if (colour) {
    col.resize(3 * nv);
    for (size_t i = 0; i < nv; ++i)
      for (int c = 0; c < 3; ++c)
        col[3 * i + size_t(c)] = srgbToLinear(m.albedo(Eigen::Index(i), c));
  }
  std::vector<uint32_t> idx(3 * nf);
  for (size_t i = 0; i < nf; ++i)
    for (int c = 0; c < 3; ++c) idx[3 * i + size_t(c)] = uint32_t(m.F(Eigen::Index(i), c));
  const size_t offV = append(m.V.data(), 12 * nv), offC = colour ? append(col.data(), 12 * nv) : 0,
               offI = append(idx.data(), 4 * idx.size());
  model.buffers.push_back(buf);
  auto view = [&](size_t off, size_t bytes, int target) {
    tinygltf::BufferView v;
    v.buffer = 0;
    v.byteOffset = off;
    v.byteLength = bytes;
    v.target = target;
    model.bufferViews.push_back(v);
    return int(model.bufferViews.size() - 1);
  };
  auto accessor = [&](int bv, int comp, size_t count, int type) {
    tinygltf::Accessor acc;
    acc.bufferView = bv;
    acc.componentType = comp;
    acc.count = count;
    acc.type = type;
    model.accessors.push_back(acc);
    return int(model.accessors.size() - 1);
  };
  const int aV = accessor(view(offV, 12 * nv, TINYGLTF_TARGET_ARRAY_BUFFER),
                          TINYGLTF_COMPONENT_TYPE_FLOAT, nv, TINYGLTF_TYPE_VEC3);
  if (nv > 0) {
    Eigen::Vector3f lo = m.V.colwise().minCoeff().transpose(),
                    hi = m.V.colwise().maxCoeff().transpose();
    model.accessors[size_t(aV)].minValues = {lo.x(), lo.y(), lo.z()};
    model.accessors[size_t(aV)].maxValues = {hi.x(), hi.y(), hi.z()};
  }
  tinygltf::Primitive prim;
  prim.attributes["POSITION"] = aV;
  if (colour)
    prim.attributes["COLOR_0"] = accessor(view(offC, 12 * nv, TINYGLTF_TARGET_ARRAY_BUFFER),
                                          TINYGLTF_COMPONENT_TYPE_FLOAT, nv, TINYGLTF_TYPE_VEC3);
  prim.indices = accessor(view(offI, 4 * idx.size(), TINYGLTF_TARGET_ELEMENT_ARRAY_BUFFER),
                          TINYGLTF_COMPONENT_TYPE_UNSIGNED_INT, idx.size(), TINYGLTF_TYPE_SCALAR);
  prim.mode = TINYGLTF_MODE_TRIANGLES;
  tinygltf::Mesh mesh;
  mesh.name = "hvr occupancy";
  mesh.primitives.push_back(prim);
  model.meshes.push_back(mesh);
  tinygltf::Node node;
  node.mesh = 0;
  model.nodes.push_back(node);
  tinygltf::Scene scene;
  scene.nodes.push_back(0);
  model.scenes.push_back(scene);
  model.defaultScene = 0;
  model.asset.version = "2.0";
  model.asset.generator = "hvr mesh";
  std::ostringstream os;
  tinygltf::TinyGLTF gltf;
  if (!gltf.WriteGltfSceneToStream(&model, os, false, true)) fail("glTF encoding failed");
  return os.str();
}

std::string encodePly(const ExtractedMesh& m) {
  const bool colour = m.albedo.rows() == m.V.rows() && m.V.rows() > 0;
  std::ostringstream os;
  os << "ply\nformat binary_little_endian 1.0\ncomment hvr mesh: PairOF occupancy level set, "
        "metres\nelement vertex "
     << m.V.rows() << "\nproperty float x\nproperty float y\nproperty float z\n";
  if (colour) os << "property uchar red\nproperty uchar green\nproperty uchar blue\n";
  os << "element face " << m.F.rows() << "\nproperty list uchar int vertex_indices\nend_header\n";
  for (Eigen::Index i = 0; i < m.V.rows(); ++i) {
    os.write(reinterpret_cast<const char*>(m.V.row(i).data()), 12);
    if (colour)
      for (int c = 0; c < 3; ++c) {
        const uint8_t u = uint8_t(std::lround(std::clamp(m.albedo(i, c), 0.f, 1.f) * 255.f));
        os.write(reinterpret_cast<const char*>(&u), 1);
      }
  }
  for (Eigen::Index i = 0; i < m.F.rows(); ++i) {
    const uint8_t three = 3;
    os.write(reinterpret_cast<const char*>(&three), 1);
    os.write(reinterpret_cast<const char*>(m.F.row(i).data()), 12);
  }
  return os.str();
}

std::string encodeObj(const ExtractedMesh& m) {
  const bool colour = m.albedo.rows() == m.V.rows() && m.V.rows() > 0;
  std::ostringstream os;
  os << "# hvr mesh: PairOF occupancy level set, metres"
     << (colour ? "; vertex colours: M_albedo (sRGB)" : "") << "\n";
  char line[160];
  for (Eigen::Index i = 0; i < m.V.rows(); ++i) {
    if (colour)
      std::snprintf(line, sizeof line, "v %.6f %.6f %.6f %.4f %.4f %.4f\n", m.V(i, 0), m.V(i, 1),
                    m.V(i, 2), std::clamp(m.albedo(i, 0), 0.f, 1.f),
                    std::clamp(m.albedo(i, 1), 0.f, 1.f), std::clamp(m.albedo(i, 2), 0.f, 1.f));
    else
      std::snprintf(line, sizeof line, "v %.6f %.6f %.6f\n", m.V(i, 0), m.V(i, 1), m.V(i, 2));
    os << line;
  }
  for (Eigen::Index i = 0; i < m.F.rows(); ++i)
    os << "f " << m.F(i, 0) + 1 << ' ' << m.F(i, 1) + 1 << ' ' << m.F(i, 2) + 1 << '\n';
  return os.str();
}

MeshFormat meshFormatOf(const std::string& path) {
  std::string ext = std::filesystem::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(),
                 [](unsigned char c) { return char(std::tolower(c)); });
  if (ext == ".glb") return MeshFormat::Glb;
  if (ext == ".ply") return MeshFormat::Ply;
  if (ext == ".obj") return MeshFormat::Obj;
  fail("mesh output ", path, ": expected a .glb, .ply or .obj file name");
}

void writeMesh(const ExtractedMesh& m, const std::string& path) {
  const MeshFormat f = meshFormatOf(path);
  const std::string bytes = f == MeshFormat::Glb   ? encodeGlb(m)
                            : f == MeshFormat::Ply ? encodePly(m)
                                                   : encodeObj(m);
  writeFileAtomic(path, bytes.data(), bytes.size());
}

double enclosedVolume(const ExtractedMesh& m) {
  double vol = 0;  // the divergence theorem: a signed tetrahedron from the origin per triangle
  for (Eigen::Index i = 0; i < m.F.rows(); ++i) {
    const Eigen::Vector3d a = m.V.row(m.F(i, 0)).cast<double>(),
                          b = m.V.row(m.F(i, 1)).cast<double>(),
                          c = m.V.row(m.F(i, 2)).cast<double>();
    vol += a.dot(b.cross(c)) / 6.0;
  }
  return vol;
}

bool isClosedManifold(const ExtractedMesh& m) {
  std::map<std::pair<int, int>, int> edges;  // directed edge -> count
  for (Eigen::Index i = 0; i < m.F.rows(); ++i)
    for (int c = 0; c < 3; ++c) ++edges[{m.F(i, c), m.F(i, (c + 1) % 3)}];
  for (const auto& [e, cnt] : edges) {
    if (cnt != 1) return false;
    auto it = edges.find({e.second, e.first});
    if (it == edges.end() || it->second != 1) return false;
  }
  return m.F.rows() > 0;
}

namespace {

// Closest point on triangle abc to p (Ericson, Real-Time Collision Detection 5.1.5), squared
// distance.
float pointTriangleDist2(const Eigen::Vector3f& p, const Eigen::Vector3f& a,
                         const Eigen::Vector3f& b, const Eigen::Vector3f& c) {
  const Eigen::Vector3f ab = b - a, ac = c - a, ap = p - a;
  const float d1 = ab.dot(ap), d2 = ac.dot(ap);
  if (d1 <= 0 && d2 <= 0) return ap.squaredNorm();
  const Eigen::Vector3f bp = p - b;
  const float d3 = ab.dot(bp), d4 = ac.dot(bp);
  if (d3 >= 0 && d4 <= d3) return bp.squaredNorm();
  const float vc = d1 * d4 - d3 * d2;
  if (vc <= 0 && d1 >= 0 && d3 <= 0) return (p - (a + ab * (d1 / (d1 - d3)))).squaredNorm();
  const Eigen::Vector3f cp = p - c;
  const float d5 = ab.dot(cp), d6 = ac.dot(cp);
  if (d6 >= 0 && d5 <= d6) return cp.squaredNorm();
  const float vb = d5 * d2 - d1 * d6;
  if (vb <= 0 && d2 >= 0 && d6 <= 0) return (p - (a + ac * (d2 / (d2 - d6)))).squaredNorm();
  const float va = d3 * d6 - d5 * d4;
  if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0)
    return (p - (b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))))).squaredNorm();
  const float den = 1.f / (va + vb + vc);
  return (p - (a + ab * (vb * den) + ac * (vc * den))).squaredNorm();
}

}  // namespace

std::vector<float> distancesToMesh(const ExtractedMesh& m, const MatX3f& V, const MatX3i& F) {
  // A uniform grid of the triangles' bounding boxes; each query searches growing cubes of cells.
  std::vector<float> out(size_t(m.V.rows()), std::numeric_limits<float>::infinity());
  if (F.rows() == 0) return out;
  const Eigen::Vector3f lo = V.colwise().minCoeff().transpose(),
                        hi = V.colwise().maxCoeff().transpose();
  const float cell = std::max((hi - lo).maxCoeff() / 64.f, 1e-6f);
  int n[3];
  for (int d = 0; d < 3; ++d) n[d] = std::max(1, int(std::ceil((hi[d] - lo[d]) / cell)) + 1);
  auto key = [&](int i, int j, int k) { return (int64_t(k) * n[1] + j) * n[0] + i; };
  std::unordered_map<int64_t, std::vector<int>> cells;
  auto cellOf = [&](float v, int d) { return std::clamp(int((v - lo[d]) / cell), 0, n[d] - 1); };
  for (Eigen::Index t = 0; t < F.rows(); ++t) {
    Eigen::Vector3f a = V.row(F(t, 0)), b = a;
    for (int c = 1; c < 3; ++c) {
      a = a.cwiseMin(V.row(F(t, c)).transpose());
      b = b.cwiseMax(V.row(F(t, c)).transpose());
    }
    for (int k = cellOf(a.z(), 2); k <= cellOf(b.z(), 2); ++k)
      for (int j = cellOf(a.y(), 1); j <= cellOf(b.y(), 1); ++j)
        for (int i = cellOf(a.x(), 0); i <= cellOf(b.x(), 0); ++i)
          cells[key(i, j, k)].push_back(int(t));
  }
  tbb::parallel_for(Eigen::Index(0), m.V.rows(), [&](Eigen::Index q) {
    const Eigen::Vector3f p = m.V.row(q);
    const int ci = cellOf(p.x(), 0), cj = cellOf(p.y(), 1), ck = cellOf(p.z(), 2);
    // Distance from p to the outside of the searched cube of cells (0 when p is outside the grid).
    float best = std::numeric_limits<float>::infinity();
    const int maxR = std::max({n[0], n[1], n[2]});
    for (int r = 0; r <= maxR; ++r) {
      for (int k = ck - r; k <= ck + r; ++k)
        for (int j = cj - r; j <= cj + r; ++j)
          for (int i = ci - r; i <= ci + r; ++i) {
            if (std::max({std::abs(i - ci), std::abs(j - cj), std::abs(k - ck)}) != r)
              continue;  // the shell of this ring only
            if (i < 0 || j < 0 || k < 0 || i >= n[0] || j >= n[1] || k >= n[2]) continue;
            auto it = cells.find(key(i, j, k));
            if (it == cells.end()) continue;
            for (int t : it->second)
              best = std::min(
                  best, pointTriangleDist2(p, V.row(F(t, 0)), V.row(F(t, 1)), V.row(F(t, 2))));
          }
      // Every triangle within r cells' distance of p's cell has been seen.
      const Eigen::Vector3f inCell =
          (p - lo) / cell - Eigen::Vector3f(float(ci), float(cj), float(ck));
      const float margin =
          (float(r) + std::min({inCell.minCoeff(), 1.f - inCell.maxCoeff(), 1.f})) * cell;
      if (best < std::numeric_limits<float>::infinity() && std::sqrt(best) <= std::max(margin, 0.f))
        break;
    }
    out[size_t(q)] = std::sqrt(best);
  });
  return out;
}

}  // namespace hvr
