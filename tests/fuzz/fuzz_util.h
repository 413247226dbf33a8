// Shared by the libFuzzer targets: parsers that take a path get the input through a per-process
// file in /dev/shm (tmpfs), rewritten for every input.
#pragma once
#include <unistd.h>

#include <cstdint>
#include <cstdio>
#include <string>

namespace hvr::fuzz {
inline std::string inputFile(const uint8_t* data, size_t size, const char* ext) {
  const std::string path = "/dev/shm/hvr-fuzz-" + std::to_string(::getpid()) + ext;
  if (FILE* f = std::fopen(path.c_str(), "wb")) {
    if (size) std::fwrite(data, 1, size, f);
    std::fclose(f);
  }
  return path;
}
}  // namespace hvr::fuzz
