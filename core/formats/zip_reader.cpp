#include "core/formats/zip_reader.h"

#include <zlib.h>

#include <cstring>

#include "core/base/error.h"

namespace hvr {

namespace {
uint16_t u16(const uint8_t* p) { return uint16_t(p[0] | p[1] << 8); }
uint32_t u32(const uint8_t* p) {
  return uint32_t(p[0]) | uint32_t(p[1]) << 8 | uint32_t(p[2]) << 16 | uint32_t(p[3]) << 24;
}
uint64_t u64(const uint8_t* p) { return uint64_t(u32(p)) | uint64_t(u32(p + 4)) << 32; }
}  // namespace

bool looksLikeZip(const uint8_t* p, size_t n) { return n >= 4 && u32(p) == 0x04034b50; }

ZipReader::ZipReader(std::vector<uint8_t> bytes, std::string name, uint64_t maxMemberBytes)
    : bytes_(std::move(bytes)), name_(std::move(name)), maxMember_(maxMemberBytes) {
  const uint8_t* b = bytes_.data();
  const uint64_t n = bytes_.size();
  if (n < 22)
    fail(name_, ": not a zip archive (", n, " bytes, shorter than an end-of-directory record)");
  // End of central directory: search backwards over the comment (at most 65535 bytes).
  int64_t eocd = -1;
  for (int64_t i = int64_t(n) - 22; i >= 0 && i >= int64_t(n) - 22 - 65535; --i)
    if (u32(b + i) == 0x06054b50) {
      eocd = i;
      break;
    }
  if (eocd < 0)
    fail(name_, ": not a zip archive or truncated (no end-of-central-directory record)");
  uint64_t count = u16(b + eocd + 10), cdSize = u32(b + eocd + 12), cdOff = u32(b + eocd + 16);
  // zip64 locator just before the EOCD.
  if (eocd >= 20 && u32(b + eocd - 20) == 0x07064b50) {
    uint64_t z64 = u64(b + eocd - 20 + 8);
    if (z64 + 56 > n || u32(b + z64) != 0x06064b50)
      fail(name_, ": corrupt zip64 end-of-directory record");
    count = u64(b + z64 + 32);
    cdSize = u64(b + z64 + 40);
    cdOff = u64(b + z64 + 48);
  }
  if (cdOff > n || cdSize > n - cdOff)
    fail(name_, ": central directory at ", cdOff, " (+", cdSize, ") lies outside the ", n,
         "-byte archive (truncated?)");
  if (count > cdSize / 46)
    fail(name_, ": central directory claims ", count, " entries in ", cdSize, " bytes");
  uint64_t p = cdOff;
  for (uint64_t i = 0; i < count; ++i) {
    if (p + 46 > cdOff + cdSize || u32(b + p) != 0x02014b50)
      fail(name_, ": corrupt central directory entry ", i);
    ZipEntry e;
    e.method = u16(b + p + 10);
    e.crc = u32(b + p + 16);
    e.compressedSize = u32(b + p + 20);
    e.size = u32(b + p + 24);
    uint16_t nameLen = u16(b + p + 28), extraLen = u16(b + p + 30), commentLen = u16(b + p + 32);
    e.localOffset = u32(b + p + 42);
    if (p + 46 + nameLen + extraLen + commentLen > cdOff + cdSize)
      fail(name_, ": central directory entry ", i, " overruns the directory");
    e.name.assign(reinterpret_cast<const char*>(b + p + 46), nameLen);
    // zip64 extra field.
    uint64_t x = p + 46 + nameLen, xe = x + extraLen;
    while (x + 4 <= xe) {
      uint16_t id = u16(b + x), len = u16(b + x + 2);
      if (x + 4 + len > xe) break;
      if (id == 0x0001) {
        uint64_t q = x + 4, qe = q + len;
        if (e.size == 0xffffffffu && q + 8 <= qe) {
          e.size = u64(b + q);
          q += 8;
        }
        if (e.compressedSize == 0xffffffffu && q + 8 <= qe) {
          e.compressedSize = u64(b + q);
          q += 8;
        }
        if (e.localOffset == 0xffffffffu && q + 8 <= qe) {
          e.localOffset = u64(b + q);
          q += 8;
        }
      }
      x += 4 + len;
    }
    if (e.method != 0 && e.method != 8)
      fail(name_, ": member '", e.name, "' uses compression method ", e.method,
           " (only stored and deflate are supported)");
    if (e.localOffset > n || e.compressedSize > n)
      fail(name_, ": member '", e.name, "' lies outside the archive (truncated?)");
    if (e.size > maxMember_)
      fail(name_, ": member '", e.name, "' declares ", e.size, " bytes, more than the limit of ",
           maxMember_);
    if (e.method == 8 && e.size > e.compressedSize * 1032 + 1024)
      fail(name_, ": member '", e.name, "' declares ", e.size, " bytes from ", e.compressedSize,
           " compressed (beyond deflate's ratio: corrupt or a zip bomb)");
    if (e.method == 0 && e.size != e.compressedSize)
      fail(name_, ": stored member '", e.name, "' has size ", e.size, " but ", e.compressedSize,
           " stored bytes");
    entries_.push_back(std::move(e));
    p += 46 + nameLen + extraLen + commentLen;
  }
}

ZipReader ZipReader::open(const std::string& path) { return ZipReader(readFileBytes(path), path); }

const ZipEntry* ZipReader::find(const std::string& name) const {
  for (auto& e : entries_)
    if (e.name == name) return &e;
  return nullptr;
}

std::vector<uint8_t> ZipReader::read(const std::string& name) const {
  const ZipEntry* e = find(name);
  if (!e) fail(name_, ": archive has no member '", name, "'");
  return read(*e);
}

std::vector<uint8_t> ZipReader::read(const ZipEntry& e) const {
  const uint8_t* b = bytes_.data();
  const uint64_t n = bytes_.size();
  if (e.localOffset + 30 > n || u32(b + e.localOffset) != 0x04034b50)
    fail(name_, ": member '", e.name, "' has a corrupt local header");
  uint64_t data = e.localOffset + 30 + u16(b + e.localOffset + 26) + u16(b + e.localOffset + 28);
  if (data > n || e.compressedSize > n - data)
    fail(name_, ": member '", e.name, "' data runs past the end of the archive (truncated?)");
  std::vector<uint8_t> out;
  if (e.method == 0) {
    out.assign(b + data, b + data + e.size);
  } else {
    out.resize(size_t(e.size));
    z_stream zs{};
    if (inflateInit2(&zs, -MAX_WBITS) != Z_OK) fail(name_, ": cannot initialise zlib");
    zs.next_in = const_cast<Bytef*>(b + data);
    zs.avail_in = uInt(std::min<uint64_t>(e.compressedSize, 0xffffffffu));
    zs.next_out = out.data();
    zs.avail_out = uInt(std::min<uint64_t>(e.size, 0xffffffffu));
    int rc = inflate(&zs, Z_FINISH);
    uint64_t produced = zs.total_out;
    inflateEnd(&zs);
    if (rc != Z_STREAM_END || produced != e.size)
      fail(name_, ": member '", e.name, "' does not inflate to its declared ", e.size,
           " bytes (corrupt archive)");
  }
  if (uint32_t(crc32(0, out.data(), uInt(out.size()))) != e.crc && out.size() < (uint64_t(1) << 32))
    fail(name_, ": member '", e.name, "' fails its CRC check (corrupt archive)");
  return out;
}

}  // namespace hvr
