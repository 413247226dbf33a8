// hvr's version: the CMake project version and the git commit the build was configured from
// (e.g. "0.1.0 (git 050e685)"); printed by --version and written into every EXR header
// (hvr/version).
#pragma once
#include <string>

namespace hvr {

const std::string& versionString();

}  // namespace hvr
