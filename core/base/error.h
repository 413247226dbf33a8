// hvr error type and formatting helpers. Every user-facing error names the field or key, the
// expected and the actual value.
#pragma once
#include <cstdint>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace hvr {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& msg) : std::runtime_error(msg) {}
};

std::string shapeStr(const std::vector<int64_t>& shape);

template <typename... Args>
[[noreturn]] void fail(Args&&... args) {
  std::ostringstream os;
  (os << ... << args);
  throw Error(os.str());
}

// Writes `bytes` to `path` atomically: a temporary file in the same folder, fsync, rename.
void writeFileAtomic(const std::string& path, const void* data, size_t size);
std::vector<uint8_t> readFileBytes(const std::string& path, size_t maxBytes = size_t(8) << 30);
// A text file read whole; fails "cannot open <what> '<path>'".
std::string readTextFile(const std::string& path, const std::string& what);

}  // namespace hvr
