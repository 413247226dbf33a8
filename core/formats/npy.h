// numpy .npy / .npz reader (tests and conformance data): little-endian numeric dtypes, C or Fortran
// order.
#pragma once
#include <string>

#include "core/base/tensor.h"

namespace hvr {

Tensor parseNpy(const uint8_t* p, size_t n, const std::string& name);
Tensor readNpy(const std::string& path);
TensorFile readNpz(const std::string& path);  // member "x.npy" -> tensor "x"

}  // namespace hvr
