// A dtype-tagged, shape-tagged array: the unit of every asset file (safetensors, torch checkpoints,
// npy).
#pragma once
#include <cstdint>
#include <map>
#include <string>
#include <vector>
#include "kernels/bf16.h"

namespace hvr {

enum class DType { F32, F64, F16, BF16, I64, I32, I16, I8, U8, BOOL };

const char* dtypeName(DType d);  // safetensors spelling: "F32", "I64", ...
size_t dtypeSize(DType d);
bool parseDType(const std::string& s, DType* out);

struct Tensor {
  DType dtype = DType::F32;
  std::vector<int64_t> shape;
  std::vector<uint8_t> data;  // little-endian, C order

  int64_t numel() const;
  // Converted copies (float16/bfloat16/float64/ints -> float; ints/bool -> int64).
  std::vector<float> toFloat() const;
  std::vector<int64_t> toInt64() const;

  static Tensor fromFloat(const std::vector<int64_t>& shape, const float* v);
  static Tensor fromInt32(const std::vector<int64_t>& shape, const int32_t* v);
  static Tensor fromInt64(const std::vector<int64_t>& shape, const int64_t* v);
};

float halfToFloat(uint16_t h);
using kern::bf16ToFloat;  // bf16 -> f32 (kernels/bf16.h)

// A named set of tensors plus a string metadata map (safetensors `__metadata__`).
struct TensorFile {
  std::map<std::string, Tensor> tensors;
  std::map<std::string, std::string> metadata;
  // Set by the safetensors reader: the file carried a digest (metadata "hvr.digest") and it
  // matched. Files without one (older hvr, other tools) load with digestVerified false; a mismatch
  // is an error.
  bool digestVerified = false;

  bool has(const std::string& key) const { return tensors.count(key) != 0; }
  // Looks up `key` and checks its shape (-1 = any extent); errors name the file kind, key,
  // expected, actual.
  const Tensor& get(const std::string& key, const std::vector<int64_t>& expectShape = {},
                    const std::string& what = "file") const;
  std::string meta(const std::string& key, const std::string& def = "") const;
};

}  // namespace hvr
