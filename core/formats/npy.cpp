#include "core/formats/npy.h"

#include <cstring>

#include "core/base/error.h"
#include "core/formats/zip_reader.h"

namespace hvr {

Tensor parseNpy(const uint8_t* p, size_t n, const std::string& name) {
  if (n < 10 || std::memcmp(p, "\x93NUMPY", 6) != 0) fail(name, ": not a .npy file");
  size_t hl, off;
  if (p[6] == 1) {
    hl = size_t(p[8] | p[9] << 8);
    off = 10;
  } else {
    if (n < 12) fail(name, ": truncated .npy header");
    hl = size_t(p[8]) | size_t(p[9]) << 8 | size_t(p[10]) << 16 | size_t(p[11]) << 24;
    off = 12;
  }
  if (off + hl > n) fail(name, ": truncated .npy header");
  std::string h(reinterpret_cast<const char*>(p + off), hl);
  auto field = [&](const std::string& key) {
    auto k = h.find("'" + key + "'");
    if (k == std::string::npos) fail(name, ": .npy header has no '", key, "'");
    auto c = h.find(':', k);
    return h.substr(c + 1);
  };
  std::string descr = field("descr");
  descr = descr.substr(descr.find('\'') + 1);
  descr = descr.substr(0, descr.find('\''));
  bool fortran = field("fortran_order").find("True") < field("fortran_order").find(',');
  std::string sh = field("shape");
  sh = sh.substr(sh.find('(') + 1, sh.find(')') - sh.find('(') - 1);
  Tensor t;
  size_t pos = 0;
  while (pos < sh.size()) {
    while (pos < sh.size() && (sh[pos] == ' ' || sh[pos] == ',')) ++pos;
    if (pos >= sh.size()) break;
    size_t e = pos;
    while (e < sh.size() && isdigit(static_cast<unsigned char>(sh[e]))) ++e;
    if (e == pos) fail(name, ": bad .npy shape");
    if (e - pos > 12)
      fail(name, ": .npy shape entry '", sh.substr(pos, 20), "' is too large (at most 2^40)");
    // at most 12 digits: cannot overflow
    const int64_t extent = std::stoll(sh.substr(pos, e - pos));
    if (extent > (int64_t(1) << 40))
      fail(name, ": .npy shape entry ", extent, " is too large (at most 2^40)");
    t.shape.push_back(extent);
    if (t.shape.size() > 8) fail(name, ": .npy has more than 8 dimensions");
    pos = e;
  }
  {
    uint64_t numel = 1;
    for (int64_t e : t.shape)
      if (e && numel > (uint64_t(1) << 40) / uint64_t(e))
        fail(name, ": .npy shape ", shapeStr(t.shape), " has more than 2^40 elements");
      else
        numel *= uint64_t(e);
  }
  struct D {
    const char* s;
    DType d;
  };
  const D table[] = {{"<f4", DType::F32}, {"<f8", DType::F64}, {"<f2", DType::F16},
                     {"<i8", DType::I64}, {"<i4", DType::I32}, {"<i2", DType::I16},
                     {"|i1", DType::I8},  {"|u1", DType::U8},  {"|b1", DType::BOOL}};
  bool found = false;
  for (auto& d : table)
    if (descr == d.s) {
      t.dtype = d.d;
      found = true;
    }
  if (!found) fail(name, ": unsupported .npy dtype '", descr, "'");
  const size_t es = dtypeSize(t.dtype), bytes = size_t(t.numel()) * es, data = off + hl;
  if (bytes > n - data) fail(name, ": .npy data truncated (", n - data, " of ", bytes, " bytes)");
  t.data.assign(p + data, p + data + bytes);
  if (fortran && t.shape.size() > 1) {
    std::vector<uint8_t> c(bytes);
    const size_t nd = t.shape.size();
    std::vector<int64_t> idx(nd, 0);
    for (int64_t e = 0; e < t.numel(); ++e) {
      int64_t fi = 0, mul = 1;
      for (size_t k = 0; k < nd; ++k) {
        fi += idx[k] * mul;
        mul *= t.shape[k];
      }
      std::memcpy(c.data() + size_t(e) * es, t.data.data() + size_t(fi) * es, es);
      for (size_t k = nd; k-- > 0;) {
        if (++idx[k] < t.shape[k]) break;
        idx[k] = 0;
      }
    }
    t.data = std::move(c);
  }
  return t;
}

Tensor readNpy(const std::string& path) {
  auto b = readFileBytes(path);
  return parseNpy(b.data(), b.size(), path);
}

TensorFile readNpz(const std::string& path) {
  ZipReader z = ZipReader::open(path);
  TensorFile f;
  for (auto& e : z.entries()) {
    auto b = z.read(e);
    std::string key = e.name.size() > 4 && e.name.substr(e.name.size() - 4) == ".npy"
                          ? e.name.substr(0, e.name.size() - 4)
                          : e.name;
    f.tensors[key] = parseNpy(b.data(), b.size(), path + ":" + e.name);
  }
  return f;
}

}  // namespace hvr
