#include <gtest/gtest.h>

#include <cstring>
#include <filesystem>

#include "core/error.h"
#include "core/safetensors.h"

using namespace hvr;

namespace {
TensorFile sample() {
  TensorFile f;
  std::vector<float> a = {1.5f, -2.f, 3.25f, 0.f, 1e-8f, 7.f};
  std::vector<int64_t> b = {-1, 0, 9000000000ll};
  std::vector<int32_t> c = {4, 5};
  f.tensors["a"] = Tensor::fromFloat({2, 3}, a.data());
  f.tensors["b"] = Tensor::fromInt64({3}, b.data());
  f.tensors["c.d"] = Tensor::fromInt32({1, 2}, c.data());
  f.metadata["format"] = "test";
  f.metadata["note"] = "hello \"world\"";
  return f;
}
void expectError(const std::vector<uint8_t>& bytes, const std::string& needle) {
  try {
    parseSafetensors(bytes.data(), bytes.size(), "x.safetensors");
    FAIL() << "expected an error containing: " << needle;
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
  }
}
std::vector<uint8_t> withHeader(const std::string& h, size_t dataBytes) {
  std::vector<uint8_t> out(8 + h.size() + dataBytes, 0);
  uint64_t n = h.size();
  std::memcpy(out.data(), &n, 8);
  std::memcpy(out.data() + 8, h.data(), h.size());
  return out;
}
}  // namespace

TEST(Safetensors, RoundTripThroughFile) {
  auto path = (std::filesystem::temp_directory_path() / "hvr_st_roundtrip.safetensors").string();
  TensorFile f = sample();
  writeSafetensors(path, f);
  TensorFile g = readSafetensors(path);
  EXPECT_EQ(g.metadata, f.metadata);
  ASSERT_EQ(g.tensors.size(), 3u);
  for (auto& [k, t] : f.tensors) {
    EXPECT_EQ(g.tensors.at(k).dtype, t.dtype);
    EXPECT_EQ(g.tensors.at(k).shape, t.shape);
    EXPECT_EQ(g.tensors.at(k).data, t.data);
  }
  EXPECT_EQ(g.tensors.at("b").toInt64()[2], 9000000000ll);
  std::filesystem::remove(path);
}

TEST(Safetensors, DtypeConversion) {
  Tensor t;
  t.dtype = DType::F16;
  t.shape = {4};
  uint16_t h[4] = {0x3c00, 0xc000, 0x0001, 0x7bff};  // 1, -2, smallest subnormal, 65504
  t.data.assign(reinterpret_cast<uint8_t*>(h), reinterpret_cast<uint8_t*>(h) + 8);
  auto v = t.toFloat();
  EXPECT_EQ(v[0], 1.f);
  EXPECT_EQ(v[1], -2.f);
  EXPECT_FLOAT_EQ(v[2], 5.9604645e-8f);
  EXPECT_EQ(v[3], 65504.f);
  EXPECT_EQ(bf16ToFloat(0x3fc0), 1.5f);
}

TEST(Safetensors, RejectsTruncatedAndInconsistentFiles) {
  auto good = serializeSafetensors(sample());
  expectError(std::vector<uint8_t>(good.begin(), good.begin() + 5), "shorter than its 8-byte header length");
  expectError(std::vector<uint8_t>(good.begin(), good.begin() + 40), "truncated");
  expectError(std::vector<uint8_t>(good.begin(), good.end() - 4), "outside the data section");
  expectError(withHeader(R"({"a":{"dtype":"F32","shape":[2,2],"data_offsets":[0,12]}})", 12), "needs 16 bytes, data_offsets give 12");
  expectError(withHeader(R"({"a":{"dtype":"Q7","shape":[1],"data_offsets":[0,4]}})", 4), "unsupported dtype");
  expectError(withHeader(R"({"a":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}})", 4), "not a non-negative integer");
  expectError(withHeader(R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[2,6]}})", 8), "overlap");
  expectError(withHeader("{not json", 0), "not valid JSON");
  std::vector<uint8_t> huge(16, 0);
  uint64_t n = 1ull << 60;
  std::memcpy(huge.data(), &n, 8);
  expectError(huge, "exceeds the limit");
}

TEST(Safetensors, LookupErrorsNameKeyAndShapes) {
  TensorFile f = sample();
  try {
    f.get("a", {3, 2}, "avatar");
    FAIL();
  } catch (const Error& e) {
    EXPECT_STREQ(e.what(), "avatar: tensor 'a' has shape (2, 3), expected (3, 2)");
  }
  EXPECT_THROW(f.get("zz", {}, "avatar"), Error);
}
