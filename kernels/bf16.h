// bfloat16 <-> f32, shared by the kernels and the file readers (core/formats/safetensors).
#pragma once
#include <bit>
#include <cstdint>

namespace hvr::kern {

// Round-to-nearest-even f32 -> bf16 (NaN kept quiet).
inline uint16_t toBf16(float x) {
  uint32_t u = std::bit_cast<uint32_t>(x);
  if ((u & 0x7fffffffu) > 0x7f800000u) return uint16_t((u >> 16) | 0x40);
  u += 0x7fffu + ((u >> 16) & 1u);
  return uint16_t(u >> 16);
}
// bf16 -> f32 (exact).
inline float bf16ToFloat(uint16_t b) { return std::bit_cast<float>(uint32_t(b) << 16); }

}  // namespace hvr::kern
