// A bounds-checked ZIP archive reader (stored and deflate members, zip64 sizes): PyTorch zip
// checkpoints and numpy .npz files. Every offset and size is checked against the archive.
#pragma once
#include <cstdint>
#include <string>
#include <vector>

namespace hvr {

struct ZipEntry {
  std::string name;
  uint16_t method = 0;  // 0 stored, 8 deflate
  uint64_t compressedSize = 0, size = 0, localOffset = 0;
  uint32_t crc = 0;
};

class ZipReader {
 public:
  // `maxMemberBytes` bounds the memory one member may take when extracted.
  ZipReader(std::vector<uint8_t> bytes, std::string name,
            uint64_t maxMemberBytes = uint64_t(4) << 30);
  static ZipReader open(const std::string& path);

  const std::vector<ZipEntry>& entries() const { return entries_; }
  const ZipEntry* find(const std::string& name) const;
  std::vector<uint8_t> read(const ZipEntry& e) const;
  std::vector<uint8_t> read(const std::string& name) const;
  const std::string& name() const { return name_; }

 private:
  std::vector<uint8_t> bytes_;
  std::string name_;
  uint64_t maxMember_;
  std::vector<ZipEntry> entries_;
};

bool looksLikeZip(const uint8_t* p, size_t n);

}  // namespace hvr
