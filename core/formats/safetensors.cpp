#include "core/formats/safetensors.h"

#include <openssl/evp.h>

#include <bit>
#include <cmath>
#include <cstring>
#include <limits>
#include <nlohmann/json.hpp>
#include <type_traits>

#include "core/base/error.h"

namespace hvr {

static_assert(std::endian::native == std::endian::little, "hvr assumes a little-endian host");

namespace {
struct DTypeInfo {
  DType d;
  const char* name;
  size_t size;
};
constexpr DTypeInfo kDTypes[] = {
    {DType::F32, "F32", 4},   {DType::F64, "F64", 8}, {DType::F16, "F16", 2},
    {DType::BF16, "BF16", 2}, {DType::I64, "I64", 8}, {DType::I32, "I32", 4},
    {DType::I16, "I16", 2},   {DType::I8, "I8", 1},   {DType::U8, "U8", 1},
    {DType::BOOL, "BOOL", 1},
};
}  // namespace

const char* dtypeName(DType d) {
  for (auto& i : kDTypes)
    if (i.d == d) return i.name;
  return "?";
}
size_t dtypeSize(DType d) {
  for (auto& i : kDTypes)
    if (i.d == d) return i.size;
  return 0;
}
bool parseDType(const std::string& s, DType* out) {
  for (auto& i : kDTypes)
    if (s == i.name) {
      *out = i.d;
      return true;
    }
  return false;
}

float halfToFloat(uint16_t h) {
  uint32_t sign = uint32_t(h & 0x8000) << 16;
  uint32_t exp = (h >> 10) & 0x1f;
  uint32_t man = h & 0x3ff;
  uint32_t bits;
  if (exp == 0) {
    if (man == 0) {
      bits = sign;
    } else {  // subnormal
      int e = -1;
      do {
        ++e;
        man <<= 1;
      } while ((man & 0x400) == 0);
      bits = sign | uint32_t(127 - 15 - e) << 23 | (man & 0x3ff) << 13;
    }
  } else if (exp == 31) {
    bits = sign | 0x7f800000u | man << 13;
  } else {
    bits = sign | (exp + 127 - 15) << 23 | man << 13;
  }
  return std::bit_cast<float>(bits);
}
int64_t Tensor::numel() const {
  int64_t n = 1;
  for (int64_t s : shape) n *= s;
  return n;
}

namespace {

template <class T>
T loadAt(const uint8_t* p, int64_t i) {
  T x;
  std::memcpy(&x, p + sizeof(T) * size_t(i), sizeof(T));
  return x;
}

// A floating-point value as an integer: only finite values in range (the conversion is undefined
// otherwise, and a hostile file may hold anything where indices are expected).
template <class Out, class F>
Out toIntegral(F x) {
  if (!(std::isfinite(x) && std::abs(double(x)) < 9.2e18))
    fail("a floating-point tensor holds ", double(x), " where an integer is expected");
  return Out(x);
}

// Every element of t converted to Out (C++'s conversion from the stored type; the 16-bit floats
// through float; to an integer type, floating values must be finite and in range).
template <class Out>
std::vector<Out> convertElements(const Tensor& t) {
  auto fromFloat = [](auto x) {
    if constexpr (std::is_integral_v<Out>)
      return toIntegral<Out>(x);
    else
      return Out(x);
  };
  const int64_t n = t.numel();
  std::vector<Out> out(static_cast<size_t>(n));
  const uint8_t* p = t.data.data();
  for (int64_t i = 0; i < n; ++i) {
    Out v = 0;
    switch (t.dtype) {
      case DType::F32: v = fromFloat(loadAt<float>(p, i)); break;
      case DType::F64: v = fromFloat(loadAt<double>(p, i)); break;
      case DType::F16: v = fromFloat(halfToFloat(loadAt<uint16_t>(p, i))); break;
      case DType::BF16: v = fromFloat(bf16ToFloat(loadAt<uint16_t>(p, i))); break;
      case DType::I64: v = Out(loadAt<int64_t>(p, i)); break;
      case DType::I32: v = Out(loadAt<int32_t>(p, i)); break;
      case DType::I16: v = Out(loadAt<int16_t>(p, i)); break;
      case DType::I8: v = Out(int8_t(p[i])); break;
      case DType::U8: v = Out(p[i]); break;
      case DType::BOOL: v = p[i] ? Out(1) : Out(0); break;
    }
    out[size_t(i)] = v;
  }
  return out;
}

}  // namespace

std::vector<float> Tensor::toFloat() const { return convertElements<float>(*this); }
std::vector<int64_t> Tensor::toInt64() const { return convertElements<int64_t>(*this); }

template <typename T>
static Tensor makeTensor(DType d, const std::vector<int64_t>& shape, const T* v) {
  Tensor t;
  t.dtype = d;
  t.shape = shape;
  t.data.resize(size_t(t.numel()) * sizeof(T));
  if (!t.data.empty()) std::memcpy(t.data.data(), v, t.data.size());
  return t;
}
Tensor Tensor::fromFloat(const std::vector<int64_t>& s, const float* v) {
  return makeTensor(DType::F32, s, v);
}
Tensor Tensor::fromInt32(const std::vector<int64_t>& s, const int32_t* v) {
  return makeTensor(DType::I32, s, v);
}
Tensor Tensor::fromInt64(const std::vector<int64_t>& s, const int64_t* v) {
  return makeTensor(DType::I64, s, v);
}

const Tensor& TensorFile::get(const std::string& key, const std::vector<int64_t>& expect,
                              const std::string& what) const {
  auto it = tensors.find(key);
  if (it == tensors.end())
    fail(what, ": missing tensor '", key, "'", expect.empty() ? "" : " of shape ",
         expect.empty() ? "" : shapeStr(expect));
  const Tensor& t = it->second;
  if (!expect.empty()) {
    bool ok = expect.size() == t.shape.size();
    for (size_t i = 0; ok && i < expect.size(); ++i) ok = expect[i] < 0 || expect[i] == t.shape[i];
    if (!ok)
      fail(what, ": tensor '", key, "' has shape ", shapeStr(t.shape), ", expected ",
           shapeStr(expect));
  }
  return t;
}

std::string TensorFile::meta(const std::string& key, const std::string& def) const {
  auto it = metadata.find(key);
  return it == metadata.end() ? def : it->second;
}

TensorFile parseSafetensors(const uint8_t* bytes, size_t size, const std::string& name) {
  constexpr uint64_t kMaxHeader = 100ull << 20;
  if (size < 8)
    fail(name, ": safetensors file is ", size, " bytes, shorter than its 8-byte header length");
  uint64_t hlen;
  std::memcpy(&hlen, bytes, 8);
  if (hlen > kMaxHeader)
    fail(name, ": safetensors header length ", hlen, " exceeds the limit ", kMaxHeader);
  if (hlen > size - 8)
    fail(name, ": safetensors header length ", hlen, " but only ", size - 8,
         " bytes follow (truncated file)");
  nlohmann::json header;
  try {
    header = nlohmann::json::parse(bytes + 8, bytes + 8 + hlen);
  } catch (const std::exception& e) {
    fail(name, ": safetensors header is not valid JSON: ", e.what());
  }
  if (!header.is_object()) fail(name, ": safetensors header is not a JSON object");
  const uint8_t* data = bytes + 8 + hlen;
  const uint64_t dataSize = size - 8 - hlen;
  TensorFile out;
  std::vector<std::pair<uint64_t, uint64_t>> ranges;
  for (auto& [key, val] : header.items()) {
    if (key == "__metadata__") {
      if (!val.is_object()) fail(name, ": __metadata__ must be an object of strings");
      for (auto& [mk, mv] : val.items()) {
        if (!mv.is_string()) fail(name, ": __metadata__ value of '", mk, "' is not a string");
        out.metadata[mk] = mv.get<std::string>();
      }
      continue;
    }
    if (!val.is_object() || !val.contains("dtype") || !val.contains("shape") ||
        !val.contains("data_offsets"))
      fail(name, ": tensor '", key, "' entry needs dtype, shape and data_offsets");
    Tensor t;
    if (!val["dtype"].is_string() || !parseDType(val["dtype"].get<std::string>(), &t.dtype))
      fail(name, ": tensor '", key, "' has unsupported dtype ", val["dtype"].dump());
    if (!val["shape"].is_array() || val["shape"].size() > 8)
      fail(name, ": tensor '", key, "' has a bad shape");
    uint64_t numel = 1;
    for (auto& s : val["shape"]) {
      if (!s.is_number_unsigned())
        fail(name, ": tensor '", key, "' shape entry ", s.dump(), " is not a non-negative integer");
      uint64_t e = s.get<uint64_t>();
      if (e > (1ull << 40) || (e && numel > (1ull << 40) / e))
        fail(name, ": tensor '", key, "' shape is too large");
      numel *= e;
      t.shape.push_back(int64_t(e));
    }
    auto& off = val["data_offsets"];
    if (!off.is_array() || off.size() != 2 || !off[0].is_number_unsigned() ||
        !off[1].is_number_unsigned())
      fail(name, ": tensor '", key, "' data_offsets must be two non-negative integers");
    uint64_t b = off[0].get<uint64_t>(), e = off[1].get<uint64_t>();
    if (b > e || e > dataSize)
      fail(name, ": tensor '", key, "' data_offsets [", b, ", ", e,
           "] outside the data section of ", dataSize, " bytes");
    if (e - b != numel * dtypeSize(t.dtype))
      fail(name, ": tensor '", key, "' of shape ", shapeStr(t.shape), " and dtype ",
           dtypeName(t.dtype), " needs ", numel * dtypeSize(t.dtype), " bytes, data_offsets give ",
           e - b);
    ranges.push_back({b, e});
    t.data.assign(data + b, data + e);
    out.tensors.emplace(key, std::move(t));
  }
  std::sort(ranges.begin(), ranges.end());
  for (size_t i = 1; i < ranges.size(); ++i)
    if (ranges[i].first < ranges[i - 1].second)
      fail(name, ": safetensors tensors overlap in the data section");
  if (auto it = out.metadata.find(kDigestKey); it != out.metadata.end()) {
    const std::string got = tensorFileDigest(out);
    if (got != it->second)
      fail(name, ": integrity check failed: the file's ", kDigestKey, " is ",
           it->second.substr(0, 80), " but its contents hash to ", got,
           " (the file is corrupted or was edited; restore it or write it again with hvr)");
    out.digestVerified = true;
  }
  return out;
}

std::string tensorFileDigest(const TensorFile& file) {
  EVP_MD_CTX* ctx = EVP_MD_CTX_new();
  if (!ctx || EVP_DigestInit_ex(ctx, EVP_sha256(), nullptr) != 1)
    fail("digest: cannot start SHA-256");
  auto add = [&](const void* p, size_t n) { EVP_DigestUpdate(ctx, p, n); };
  auto addStr = [&](const std::string& s) {
    add(s.data(), s.size() + 1);
  };  // with its terminating NUL
  auto addU64 = [&](uint64_t v) { add(&v, 8); };
  addStr("hvr-digest-v1");
  for (auto& [k, v] : file.metadata)
    if (k != kDigestKey) {
      addStr(k);
      addU64(v.size());
      add(v.data(), v.size());
    }
  addStr("tensors");
  for (auto& [k, t] : file.tensors) {
    addStr(k);
    addStr(dtypeName(t.dtype));
    addU64(t.shape.size());
    for (int64_t e : t.shape) addU64(uint64_t(e));
    addU64(t.data.size());
    if (!t.data.empty()) add(t.data.data(), t.data.size());
  }
  unsigned char md[EVP_MAX_MD_SIZE];
  unsigned int len = 0;
  EVP_DigestFinal_ex(ctx, md, &len);
  EVP_MD_CTX_free(ctx);
  static const char* hex = "0123456789abcdef";
  std::string out = "sha256:";
  for (unsigned int i = 0; i < len; ++i) {
    out.push_back(hex[md[i] >> 4]);
    out.push_back(hex[md[i] & 15]);
  }
  return out;
}

TensorFile readSafetensors(const std::string& path) {
  auto bytes = readFileBytes(path);
  return parseSafetensors(bytes.data(), bytes.size(), path);
}

std::vector<uint8_t> serializeSafetensors(const TensorFile& file) {
  nlohmann::json header = nlohmann::json::object();
  {
    nlohmann::json m = nlohmann::json::object();
    for (auto& [k, v] : file.metadata) m[k] = v;
    m[kDigestKey] = tensorFileDigest(file);  // always current: over exactly what is written
    header["__metadata__"] = m;
  }
  uint64_t off = 0;
  for (auto& [k, t] : file.tensors) {
    if (uint64_t(t.numel()) * dtypeSize(t.dtype) != t.data.size())
      fail("tensor '", k, "' has ", t.data.size(), " bytes, its shape needs ",
           t.numel() * int64_t(dtypeSize(t.dtype)));
    header[k] = {{"dtype", dtypeName(t.dtype)},
                 {"shape", t.shape},
                 {"data_offsets", {off, off + t.data.size()}}};
    off += t.data.size();
  }
  std::string h = header.dump();
  while ((h.size() + 8) % 8) h.push_back(' ');  // align data to 8 bytes
  std::vector<uint8_t> out(8 + h.size() + off);
  uint64_t hl = h.size();
  std::memcpy(out.data(), &hl, 8);
  std::memcpy(out.data() + 8, h.data(), h.size());
  uint8_t* p = out.data() + 8 + h.size();
  for (auto& [k, t] : file.tensors) {
    if (!t.data.empty()) std::memcpy(p, t.data.data(), t.data.size());
    p += t.data.size();
  }
  return out;
}

void writeSafetensors(const std::string& path, const TensorFile& file) {
  auto bytes = serializeSafetensors(file);
  writeFileAtomic(path, bytes.data(), bytes.size());
}

}  // namespace hvr
