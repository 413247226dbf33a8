// Image files: EXR (encode to memory or a file; a checked read whose header walk refuses hostile
// windows before OpenEXR allocates), PNG and JPEG (8-bit encode/decode with size limits), the sRGB
// transfer and the camera attributes. Why one file of ~560 lines: these share the Image type's
// channel conventions and the size limits; each format is a section.
#include "core/image/image_io.h"

#include <ImathMatrix.h>
#include <ImfChannelList.h>
#include <ImfFrameBuffer.h>
#include <ImfHeader.h>
#include <ImfIO.h>
#include <ImfInputFile.h>
#include <ImfMatrixAttribute.h>
#include <ImfOutputFile.h>
#include <ImfStandardAttributes.h>
#include <ImfStringAttribute.h>
#include <ImfThreading.h>
#include <half.h>

#include <png.h>
#include <turbojpeg.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <thread>

#include "core/base/error.h"
#include "core/base/version.h"
#include "core/geometry/camera.h"

namespace hvr {

const char* const kLinearRec709 = "linear, Rec.709 primaries, D65 white (PNG previews: sRGB)";

bool isLinearColour(const Image& img) {
  auto it = img.attributes.find("colour");
  return it != img.attributes.end() && it->second.rfind("linear", 0) == 0;
}

bool premultipliedColour(const Image& img) {
  return isLinearColour(img) && !img.attributes.count("alpha");
}

float straightCodeFromLinear(float v, float a, bool premultiplied) {
  if (!std::isfinite(v)) return 0.f;
  const float inv = premultiplied && a > 0.f && std::isfinite(a) ? 1.f / a : 1.f;
  return srgbFromLinear(std::clamp(v * inv, 0.f, 1.f));
}

float linearFromSrgb(float c) {
  const float a = std::abs(c);
  const float l = a <= 0.04045f ? a / 12.92f
                  : a <= 1.f    ? std::pow((a + 0.055f) / 1.055f, 2.4f)
                                : 1.f + (a - 1.f) * 2.4f / 1.055f;
  return std::copysign(l, c);
}

float srgbFromLinear(float l) {
  const float a = std::abs(l);
  const float c = a <= 0.0031308f ? a * 12.92f
                  : a <= 1.f      ? 1.055f * std::pow(a, 1.f / 2.4f) - 0.055f
                                  : 1.f + (a - 1.f) * 1.055f / 2.4f;
  return std::copysign(c, l);
}

bool parseCompression(const std::string& s, ExrCompression* out) {
  if (s == "none")
    *out = ExrCompression::None;
  else if (s == "zip")
    *out = ExrCompression::Zip;
  else if (s == "piz")
    *out = ExrCompression::Piz;
  else if (s == "dwaa")
    *out = ExrCompression::Dwaa;
  else
    return false;
  return true;
}

Channel& Image::add(const std::string& name, PixelType type) {
  Channel c;
  c.name = name;
  c.type = type;
  if (type == PixelType::UInt)
    c.idata.assign(size_t(width) * size_t(height), 0u);
  else
    c.data.assign(size_t(width) * size_t(height), 0.f);
  channels.push_back(std::move(c));
  return channels.back();
}

const Channel* Image::find(const std::string& name) const {
  for (auto& c : channels)
    if (c.name == name) return &c;
  return nullptr;
}

namespace {
// In-memory output stream for OpenEXR.
class MemOStream : public Imf::OStream {
 public:
  MemOStream() : Imf::OStream("memory") {}
  void write(const char c[], int n) override {
    if (pos_ + size_t(n) > buf_.size()) buf_.resize(pos_ + size_t(n));
    std::memcpy(buf_.data() + pos_, c, size_t(n));
    pos_ += size_t(n);
  }
  uint64_t tellp() override { return pos_; }
  void seekp(uint64_t pos) override { pos_ = pos; }
  std::vector<uint8_t> buf_;
  size_t pos_ = 0;
};
Imath::M44f toImath(const Mat4f& m) {
  // OpenEXR matrices act on row vectors: p' = p M, so store the transpose.
  Imath::M44f r;
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) r[i][j] = m(j, i);
  return r;
}
}  // namespace

int exrThreads() {
  static const int n = [] {
    const int t = int(std::clamp(std::thread::hardware_concurrency(), 1u, 4u));
    if (t > 1) Imf::setGlobalThreadCount(t);
    return t;
  }();
  return n;
}

std::vector<uint8_t> encodeExr(const Image& img, ExrCompression c, int threads) {
  if (img.width <= 0 || img.height <= 0) fail("EXR: empty image ", img.width, "x", img.height);
  Imf::Header h(img.width, img.height);
  switch (c) {
    case ExrCompression::None: h.compression() = Imf::NO_COMPRESSION; break;
    case ExrCompression::Zip: h.compression() = Imf::ZIP_COMPRESSION; break;
    case ExrCompression::Piz: h.compression() = Imf::PIZ_COMPRESSION; break;
    case ExrCompression::Dwaa: h.compression() = Imf::DWAA_COMPRESSION; break;
  }
  h.insert("hvr/version", Imf::StringAttribute(versionString()));  // every EXR hvr writes
  for (auto& [k, v] : img.attributes)
    if (k != "version") h.insert("hvr/" + k, Imf::StringAttribute(v));
  if (isLinearColour(img))
    Imf::addChromaticities(h, Imf::Chromaticities());  // Rec.709 primaries, D65 white
  if (img.hasCamera) {
    Imf::addWorldToCamera(h, toImath(img.worldToCamera));
    Imf::addWorldToNDC(h, toImath(img.worldToNDC));
  }
  const size_t n = size_t(img.width) * size_t(img.height);
  std::vector<std::vector<half>> halves;
  halves.reserve(img.channels.size());
  Imf::FrameBuffer fb;
  for (auto& ch : img.channels) {
    if ((ch.type == PixelType::UInt ? ch.idata.size() : ch.data.size()) != n)
      fail("EXR: channel '", ch.name, "' has the wrong number of pixels");
    if (ch.type == PixelType::Half) {
      h.channels().insert(ch.name, Imf::Channel(Imf::HALF));
      halves.emplace_back(n);
      for (size_t i = 0; i < n; ++i) halves.back()[i] = half(ch.data[i]);
      fb.insert(ch.name, Imf::Slice(Imf::HALF, reinterpret_cast<char*>(halves.back().data()),
                                    sizeof(half), sizeof(half) * size_t(img.width)));
    } else if (ch.type == PixelType::Float) {
      h.channels().insert(ch.name, Imf::Channel(Imf::FLOAT));
      fb.insert(
          ch.name,
          Imf::Slice(Imf::FLOAT, const_cast<char*>(reinterpret_cast<const char*>(ch.data.data())),
                     sizeof(float), sizeof(float) * size_t(img.width)));
    } else {
      h.channels().insert(ch.name, Imf::Channel(Imf::UINT));
      fb.insert(
          ch.name,
          Imf::Slice(Imf::UINT, const_cast<char*>(reinterpret_cast<const char*>(ch.idata.data())),
                     sizeof(uint32_t), sizeof(uint32_t) * size_t(img.width)));
    }
  }
  MemOStream os;
  {
    // Line blocks compressed by OpenEXR's own pool, written in order: the same bytes for any count
    // (test ImageCodecs.ExrBytesDoNotDependOnTheEncodingThreads). 128x128 live frames: ZIP 5.2
    // -> 3.5 ms, PIZ 10.1 -> 7.0 ms with 2 threads.
    Imf::OutputFile out(os, h, threads > 0 ? std::min(threads, exrThreads()) : exrThreads());
    out.setFrameBuffer(fb);
    out.writePixels(img.height);
  }
  return std::move(os.buf_);
}

void writeExr(const std::string& path, const Image& img, ExrCompression c) {
  auto bytes = encodeExr(img, c);
  writeFileAtomic(path, bytes.data(), bytes.size());
}

std::vector<uint8_t> encodePng(const Image& img) {
  const Channel *r = img.find("R"), *g = img.find("G"), *b = img.find("B"), *a = img.find("A");
  if (!r || !g || !b || !a) fail("PNG preview needs channels R, G, B, A");
  if (img.width < 1 || img.height < 1) fail("PNG: empty image ", img.width, "x", img.height);
  const size_t n = size_t(img.width) * size_t(img.height);
  std::vector<uint8_t> px(n * 4);
  auto q = [](float v) {
    return uint8_t(std::lround(std::clamp(std::isfinite(v) ? v : 0.f, 0.f, 1.f) * 255.f));
  };
  // linear light -> straight sRGB code values; data views as they are
  const bool srgb = isLinearColour(img);
  const bool straighten = premultipliedColour(img);
  for (size_t i = 0; i < n; ++i) {
    const float al = a->data[i];
    auto qc = [&](float v) { return q(srgb ? straightCodeFromLinear(v, al, straighten) : v); };
    px[4 * i + 0] = qc(r->data[i]);
    px[4 * i + 1] = qc(g->data[i]);
    px[4 * i + 2] = qc(b->data[i]);
    px[4 * i + 3] = q(al);
  }
  return encodePng8(img.width, img.height, 4, px.data());
}

void writePng(const std::string& path, const Image& img) {
  const auto bytes = encodePng(img);
  writeFileAtomic(path, bytes.data(), bytes.size());
}

// 8-bit images go through libpng's simplified API and TurboJPEG: both report errors as return codes
// (no setjmp), both read from and write to memory, and neither drags in the codecs, LLVM and GDAL
// that OpenImageIO's runtime brings (the container image, docs/deploy.md).
std::vector<uint8_t> encodePng8(int width, int height, int channels, const uint8_t* px) {
  if (width < 1 || height < 1 || channels < 1 || channels > 4)
    fail("PNG: cannot encode ", width, "x", height, "x", channels);
  png_image im;
  std::memset(&im, 0, sizeof im);
  im.version = PNG_IMAGE_VERSION;
  im.width = png_uint_32(width);
  im.height = png_uint_32(height);
  im.format = channels == 1   ? PNG_FORMAT_GRAY
              : channels == 2 ? PNG_FORMAT_GA
              : channels == 3 ? PNG_FORMAT_RGB
                              : PNG_FORMAT_RGBA;
  png_alloc_size_t size = 0;
  if (!png_image_write_to_memory(&im, nullptr, &size, 0, px, 0, nullptr))
    fail("PNG: cannot encode: ", im.message);
  std::vector<uint8_t> buf(size);
  if (!png_image_write_to_memory(&im, buf.data(), &size, 0, px, 0, nullptr))
    fail("PNG: cannot encode: ", im.message);
  buf.resize(size);
  return buf;
}

static std::vector<uint8_t> encodeJpeg8(int width, int height, int channels, const uint8_t* px) {
  if (channels != 1 && channels != 3) fail("JPEG: ", channels, " channels; JPEG holds 1 or 3");
  tjhandle tj = tjInitCompress();
  if (!tj) fail("JPEG: no encoder: ", tjGetErrorStr2(nullptr));
  unsigned char* out = nullptr;
  unsigned long size = 0;
  const int rc =
      tjCompress2(tj, px, width, 0, height, channels == 1 ? TJPF_GRAY : TJPF_RGB, &out, &size,
                  channels == 1 ? TJSAMP_GRAY : TJSAMP_444, 95, TJFLAG_ACCURATEDCT);
  std::string err = rc != 0 ? tjGetErrorStr2(tj) : "";
  std::vector<uint8_t> buf;
  if (rc == 0) buf.assign(out, out + size);
  tjFree(out);
  tjDestroy(tj);
  if (rc != 0) fail("JPEG: cannot encode: ", err);
  return buf;
}

void writeImage8(const std::string& path, int width, int height, int channels, const uint8_t* px) {
  const size_t dot = path.rfind('.');
  std::string ext = dot == std::string::npos ? "" : path.substr(dot + 1);
  for (char& c : ext) c = char(std::tolower(static_cast<unsigned char>(c)));
  std::vector<uint8_t> bytes;
  if (ext == "png")
    bytes = encodePng8(width, height, channels, px);
  else if (ext == "jpg" || ext == "jpeg")
    bytes = encodeJpeg8(width, height, channels, px);
  else
    fail("image '", path, "': hvr writes .png and .jpg images, not '.", ext, "'");
  writeFileAtomic(path, bytes.data(), bytes.size());
}

static void checkImageSize(const std::string& path, long w, long h, int channels, int maxSide) {
  if (w < 1 || h < 1 || w > maxSide || h > maxSide || channels < 1 || channels > 4)
    fail("image '", path, "': ", w, "x", h, "x", channels, " outside 1..", maxSide,
         " pixels per side and 1..4 channels");
}

static Image8 decodePng(const std::string& path, const std::vector<uint8_t>& b, int maxSide) {
  png_image im;
  std::memset(&im, 0, sizeof im);
  im.version = PNG_IMAGE_VERSION;
  if (!png_image_begin_read_from_memory(&im, b.data(), b.size()))
    fail("image '", path, "': PNG: ", im.message);
  const bool color = im.format & PNG_FORMAT_FLAG_COLOR, alpha = im.format & PNG_FORMAT_FLAG_ALPHA;
  // a 16-bit file: read 16 bits, keep the top 8 (no gamma)
  const bool wide = im.format & PNG_FORMAT_FLAG_LINEAR;
  Image8 out;
  out.channels = (color ? 3 : 1) + (alpha ? 1 : 0);
  if (long(im.width) > maxSide || long(im.height) > maxSide) {
    const long w = long(im.width), h = long(im.height);
    png_image_free(&im);
    checkImageSize(path, w, h, out.channels, maxSide);
  }
  out.width = int(im.width);
  out.height = int(im.height);
  const size_t n = size_t(out.width) * size_t(out.height) * size_t(out.channels);
  im.format = (color ? PNG_FORMAT_FLAG_COLOR : 0) | (alpha ? PNG_FORMAT_FLAG_ALPHA : 0) |
              (wide ? PNG_FORMAT_FLAG_LINEAR : 0);
  if (wide) {
    // The simplified API treats 16-bit data as linear and would sRGB-encode it into 8 bits; hvr
    // keeps code values (as OpenImageIO did): the 16-bit value scaled to 8 bits.
    std::vector<uint16_t> w16(n);
    if (!png_image_finish_read(&im, nullptr, w16.data(), 0, nullptr))
      fail("image '", path, "': PNG: ", im.message);
    out.px.resize(n);
    const size_t ch = size_t(out.channels);
    for (size_t i = 0; i < n; i += ch) {
      // Linear formats come with associated alpha: undo it, so colour is the file's colour.
      const uint32_t a = alpha ? w16[i + ch - 1] : 65535u;
      for (size_t c = 0; c < ch; ++c) {
        uint32_t v = w16[i + c];
        if (alpha && c + 1 < ch)
          v = a == 0 ? 0 : std::min<uint32_t>(65535u, (v * 65535u + a / 2) / a);
        out.px[i + c] = uint8_t((v * 255u + 32767u) / 65535u);
      }
    }
  } else {
    out.px.resize(n);
    if (!png_image_finish_read(&im, nullptr, out.px.data(), 0, nullptr))
      fail("image '", path, "': PNG: ", im.message);
  }
  return out;
}

static Image8 decodeJpeg(const std::string& path, const std::vector<uint8_t>& b, int maxSide) {
  tjhandle tj = tjInitDecompress();
  if (!tj) fail("JPEG: no decoder: ", tjGetErrorStr2(nullptr));
  int w = 0, h = 0, subsamp = 0, space = 0;
  Image8 out;
  std::string err;
  if (tjDecompressHeader3(tj, b.data(), (unsigned long)b.size(), &w, &h, &subsamp, &space) != 0) {
    err = std::string("JPEG: ") + tjGetErrorStr2(tj);
  } else if (w < 1 || h < 1 || w > maxSide || h > maxSide) {
    tjDestroy(tj);
    checkImageSize(path, w, h, 3, maxSide);
  } else {
    out.width = w;
    out.height = h;
    out.channels = space == TJCS_GRAY ? 1 : 3;
    out.px.resize(size_t(w) * size_t(h) * size_t(out.channels));
    if (tjDecompress2(tj, b.data(), (unsigned long)b.size(), out.px.data(), w, 0, h,
                      out.channels == 1 ? TJPF_GRAY : TJPF_RGB,
                      TJFLAG_ACCURATEDCT | TJFLAG_STOPONWARNING | TJFLAG_LIMITSCANS) != 0)
      err = std::string("JPEG: ") + tjGetErrorStr2(tj);
  }
  tjDestroy(tj);
  if (!err.empty()) fail("image '", path, "': ", err);
  return out;
}

Image8 readImage8(const std::string& path, int maxSide) {
  // A PNG or JPEG of maxSide x maxSide x 4 is well below this; the limit only stops a hostile file
  // early.
  const std::vector<uint8_t> b = readFileBytes(path, size_t(1) << 30);
  auto starts = [&](std::initializer_list<uint8_t> magic) {
    return b.size() >= magic.size() && std::equal(magic.begin(), magic.end(), b.begin());
  };
  if (starts({0x89, 'P', 'N', 'G', 0x0d, 0x0a, 0x1a, 0x0a})) return decodePng(path, b, maxSide);
  if (starts({0xff, 0xd8, 0xff})) return decodeJpeg(path, b, maxSide);
  fail("image '", path,
       "': not a PNG or JPEG file (hvr reads 8- and 16-bit PNG and JPEG; convert other formats "
       "first, "
       "e.g. `oiiotool in.tif -d uint8 -o in.png`)");
}

// OpenEXR 3.1 allocates an attribute's declared size before reading it (a 60-byte file can ask for
// gigabytes); hvr walks the header first and refuses sizes beyond the file.
static void checkExrHeader(const std::string& path) {
  const std::vector<uint8_t> b = readFileBytes(path, size_t(4) << 30);
  if (b.size() < 8 || b[0] != 0x76 || b[1] != 0x2f || b[2] != 0x31 || b[3] != 0x01)
    fail("EXR '", path, "': not an OpenEXR file");
  const bool multipart = (b[5] & 0x10) != 0;
  // OpenEXR's limit: 31 bytes unless the long-names flag is set
  const size_t maxName = (b[5] & 0x04) ? 255 : 31;
  size_t p = 8;
  auto cstr = [&](const char* what) {
    const size_t start = p;
    while (p < b.size() && b[p] != 0 && p - start <= maxName) ++p;
    if (p >= b.size() || b[p] != 0)
      fail("EXR '", path, "': header ", what, " at byte ", start,
           " is not a terminated name of at most ", maxName, " bytes");
    ++p;
    return p - start - 1;
  };
  for (int part = 0; part < 4096; ++part) {
    for (int attr = 0;; ++attr) {
      if (attr > 10000) fail("EXR '", path, "': more than 10000 header attributes");
      const size_t nameStart = p;
      if (cstr("attribute name") == 0) break;  // end of this header
      const size_t typeStart = p;
      cstr("attribute type");
      if (p + 4 > b.size()) fail("EXR '", path, "': header truncated");
      int32_t n;
      std::memcpy(&n, b.data() + p, 4);
      p += 4;
      if (n < 0 || size_t(n) > b.size() - p)
        fail("EXR '", path, "': header attribute at byte ", p - 4, " declares ", n, " bytes, only ",
             b.size() - p, " remain");
      // OpenEXR reads fixed-size types and channel lists by their structure, not by the declared
      // size; a size that disagrees would make its reader continue mid-value (and allocate what
      // garbage says).
      static const std::pair<const char*, int> fixed[] = {{"int", 4},
                                                          {"float", 4},
                                                          {"double", 8},
                                                          {"box2i", 16},
                                                          {"box2f", 16},
                                                          {"v2i", 8},
                                                          {"v2f", 8},
                                                          {"v2d", 16},
                                                          {"v3i", 12},
                                                          {"v3f", 12},
                                                          {"v3d", 24},
                                                          {"m33f", 36},
                                                          {"m44f", 64},
                                                          {"m33d", 72},
                                                          {"m44d", 128},
                                                          {"compression", 1},
                                                          {"lineOrder", 1},
                                                          {"envmap", 1},
                                                          {"deepImageState", 1},
                                                          {"chromaticities", 32},
                                                          {"rational", 8},
                                                          {"timecode", 8},
                                                          {"keycode", 28},
                                                          {"tiledesc", 9}};
      const std::string type(reinterpret_cast<const char*>(b.data()) + typeStart);
      for (auto& [t, sz] : fixed)
        if (type == t && n != sz)
          fail("EXR '", path, "': header attribute of type ", type, " declares ", n,
               " bytes, expected ", sz);
      // OpenEXR sizes its line buffers from the data window (and tiles) when it opens the file,
      // before hvr could check them: a window of 2^31 pixels asked for gigabytes (found by the
      // image fuzzer).
      const std::string name(reinterpret_cast<const char*>(b.data()) + nameStart);
      if (name == "dataWindow" && type == "box2i") {
        int32_t w[4];
        std::memcpy(w, b.data() + p, 16);
        const int64_t width = int64_t(w[2]) - w[0] + 1, height = int64_t(w[3]) - w[1] + 1;
        if (width < 1 || height < 1 || width > kMaxImageSide || height > kMaxImageSide)
          fail("EXR '", path, "': data window ", width, "x", height, " outside 1..", kMaxImageSide,
               " pixels per side");
      }
      if (type == "tiledesc") {
        uint32_t t[2];
        std::memcpy(t, b.data() + p, 8);
        if (t[0] < 1 || t[1] < 1 || t[0] > uint32_t(kMaxImageSide) ||
            t[1] > uint32_t(kMaxImageSide))
          fail("EXR '", path, "': tiles of ", t[0], "x", t[1], " outside 1..", kMaxImageSide,
               " pixels per side");
      }
      if (type == "chlist") {
        size_t q = p;
        const size_t end = p + size_t(n);
        while (true) {
          const size_t s0 = q;
          while (q < end && b[q] != 0 && q - s0 <= maxName) ++q;
          if (q >= end || b[q] != 0)
            fail("EXR '", path, "': channel list entry at byte ", s0,
                 " is not a terminated name inside the attribute");
          const bool last = q == s0;
          ++q;
          if (last) break;
          q += 16;  // pixel type, pLinear + reserved, x and y sampling
          if (q > end) fail("EXR '", path, "': channel list runs past its declared ", n, " bytes");
        }
        if (q != end)
          fail("EXR '", path, "': channel list is ", q - p, " bytes, its attribute declares ", n);
      }
      p += size_t(n);
    }
    if (!multipart || (p < b.size() && b[p] == 0)) return;
  }
  fail("EXR '", path, "': more than 4096 parts");
}

static Image readExrChecked(const std::string& path);

Image readExr(const std::string& path) {
  try {
    return readExrChecked(path);
  } catch (const Error&) {
    throw;
  } catch (
      const std::exception& e) {  // OpenEXR's own (Iex) exceptions: a damaged file, named as such
    fail("EXR '", path, "': ", std::string(e.what()).substr(0, 300));
  }
}

static Image readExrChecked(const std::string& path) {
  checkExrHeader(path);
  Imf::InputFile in(path.c_str());
  auto dw = in.header().dataWindow();
  Image img;
  const int64_t w = int64_t(dw.max.x) - dw.min.x + 1, h = int64_t(dw.max.y) - dw.min.y + 1;
  if (w < 1 || h < 1 || w > kMaxImageSide || h > kMaxImageSide)
    fail("EXR '", path, "': data window ", w, "x", h, " outside 1..", kMaxImageSide,
         " pixels per side");
  int nch = 0;
  for (auto it = in.header().channels().begin(); it != in.header().channels().end(); ++it) ++nch;
  if (nch > 256) fail("EXR '", path, "': ", nch, " channels, more than 256");
  img.width = int(w);
  img.height = int(h);
  Imf::FrameBuffer fb;
  const size_t n = size_t(img.width) * size_t(img.height);
  for (auto it = in.header().channels().begin(); it != in.header().channels().end(); ++it) {
    if (it.channel().xSampling != 1 || it.channel().ySampling != 1)
      fail("EXR '", path, "': channel '", std::string(it.name()).substr(0, 40), "' is subsampled (",
           it.channel().xSampling, "x", it.channel().ySampling,
           "); hvr reads full-resolution channels");
    Channel c;
    c.name = it.name();
    c.type = it.channel().type == Imf::UINT
                 ? PixelType::UInt
                 : (it.channel().type == Imf::HALF ? PixelType::Half : PixelType::Float);
    img.channels.push_back(std::move(c));
  }
  // Slices addressed from the data window's origin: OpenEXR writes pixel (x, y) at base + x xStride
  // + y yStride in absolute coordinates, so a window not at (0, 0) with a plain base pointer wrote
  // outside the buffer (found by the image fuzzer: heap corruption behind OpenEXR's uninstrumented
  // writes).
  for (auto& c : img.channels) {
    if (c.type == PixelType::UInt) {
      c.idata.assign(n, 0);
      fb.insert(c.name, Imf::Slice::Make(Imf::UINT, c.idata.data(), dw, 4, 4 * size_t(img.width)));
    } else {
      c.data.assign(n, 0.f);
      fb.insert(c.name, Imf::Slice::Make(Imf::FLOAT, c.data.data(), dw, 4, 4 * size_t(img.width)));
    }
  }
  in.setFrameBuffer(fb);
  in.readPixels(dw.min.y, dw.max.y);
  for (auto it = in.header().begin(); it != in.header().end(); ++it) {
    std::string name = it.name();
    if (name.rfind("hvr/", 0) == 0)
      if (auto* s = dynamic_cast<const Imf::StringAttribute*>(&it.attribute()))
        img.attributes[name.substr(4)] = s->value();
  }
  return img;
}

void setCameraAttributes(const Camera& cam, Image* img) {
  img->hasCamera = true;
  Mat4f w2c = Mat4f::Identity();
  w2c.topLeftCorner<3, 3>() = cam.R;
  w2c.topRightCorner<3, 1>() = cam.t;
  img->worldToCamera = w2c;
  // NDC in [-1, 1] from pixel coordinates (x right, y down); projective, w = camera depth.
  Mat4f K = Mat4f::Zero();
  K(0, 0) = 2.f * cam.fx / float(cam.width);
  K(0, 2) = 2.f * cam.cx / float(cam.width) - 1.f;
  K(1, 1) = 2.f * cam.fy / float(cam.height);
  K(1, 2) = 2.f * cam.cy / float(cam.height) - 1.f;
  K(2, 2) = 1.f;
  K(3, 2) = 1.f;
  img->worldToNDC = K * w2c;
}

}  // namespace hvr
