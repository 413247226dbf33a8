#include "core/image_io.h"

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
#include <half.h>

#include <OpenImageIO/filesystem.h>
#include <OpenImageIO/imageio.h>
#include <algorithm>
#include <cmath>
#include <cstring>

#include "core/camera.h"
#include "core/error.h"
#include "core/version.h"

namespace hvr {

bool parseCompression(const std::string& s, ExrCompression* out) {
  if (s == "none") *out = ExrCompression::None;
  else if (s == "zip") *out = ExrCompression::Zip;
  else if (s == "piz") *out = ExrCompression::Piz;
  else if (s == "dwaa") *out = ExrCompression::Dwaa;
  else return false;
  return true;
}

Channel& Image::add(const std::string& name, PixelType type) {
  Channel c;
  c.name = name;
  c.type = type;
  if (type == PixelType::UInt) c.idata.assign(size_t(width) * size_t(height), 0u);
  else c.data.assign(size_t(width) * size_t(height), 0.f);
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

std::vector<uint8_t> encodeExr(const Image& img, ExrCompression c) {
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
      fb.insert(ch.name, Imf::Slice(Imf::HALF, reinterpret_cast<char*>(halves.back().data()), sizeof(half),
                                    sizeof(half) * size_t(img.width)));
    } else if (ch.type == PixelType::Float) {
      h.channels().insert(ch.name, Imf::Channel(Imf::FLOAT));
      fb.insert(ch.name, Imf::Slice(Imf::FLOAT, const_cast<char*>(reinterpret_cast<const char*>(ch.data.data())),
                                    sizeof(float), sizeof(float) * size_t(img.width)));
    } else {
      h.channels().insert(ch.name, Imf::Channel(Imf::UINT));
      fb.insert(ch.name, Imf::Slice(Imf::UINT, const_cast<char*>(reinterpret_cast<const char*>(ch.idata.data())),
                                    sizeof(uint32_t), sizeof(uint32_t) * size_t(img.width)));
    }
  }
  MemOStream os;
  {
    Imf::OutputFile out(os, h, 1);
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
  auto q = [](float v) { return uint8_t(std::lround(std::clamp(std::isfinite(v) ? v : 0.f, 0.f, 1.f) * 255.f)); };
  for (size_t i = 0; i < n; ++i) {
    px[4 * i + 0] = q(r->data[i]);
    px[4 * i + 1] = q(g->data[i]);
    px[4 * i + 2] = q(b->data[i]);
    px[4 * i + 3] = q(a->data[i]);
  }
  // In memory through an I/O proxy: no temporary file, so an unwritable TMPDIR cannot fail a render.
  std::vector<unsigned char> buf;
  OIIO::Filesystem::IOVecOutput proxy(buf);
  auto out = OIIO::ImageOutput::create("png", &proxy);
  if (!out) fail("PNG: no encoder: ", OIIO::geterror());
  OIIO::ImageSpec spec(img.width, img.height, 4, OIIO::TypeDesc::UINT8);
  if (!out->open("preview.png", spec) || !out->write_image(OIIO::TypeDesc::UINT8, px.data()) || !out->close())
    fail("PNG: cannot encode: ", out->geterror());
  return std::vector<uint8_t>(buf.begin(), buf.end());
}

void writePng(const std::string& path, const Image& img) {
  const auto bytes = encodePng(img);
  writeFileAtomic(path, bytes.data(), bytes.size());
}

void writeImage8(const std::string& path, int width, int height, int channels, const uint8_t* px) {
  const size_t dot = path.rfind('.');
  std::string tmp = path + ".tmp" + (dot == std::string::npos ? std::string(".png") : path.substr(dot));
  auto out = OIIO::ImageOutput::create(tmp);
  if (!out) fail("image: cannot create '", tmp, "': ", OIIO::geterror());
  OIIO::ImageSpec spec(width, height, channels, OIIO::TypeDesc::UINT8);
  if (!out->open(tmp, spec) || !out->write_image(OIIO::TypeDesc::UINT8, px) || !out->close())
    fail("image: cannot write '", tmp, "': ", out->geterror());
  if (std::rename(tmp.c_str(), path.c_str()) != 0) fail("image: cannot rename '", tmp, "' to '", path, "'");
}

Image8 readImage8(const std::string& path, int maxSide) {
  auto in = OIIO::ImageInput::open(path);
  if (!in) fail("image: cannot open '", path, "': ", OIIO::geterror());
  const OIIO::ImageSpec& spec = in->spec();
  if (spec.width < 1 || spec.height < 1 || spec.width > maxSide || spec.height > maxSide || spec.nchannels < 1 || spec.nchannels > 4)
    fail("image '", path, "': ", spec.width, "x", spec.height, "x", spec.nchannels, " outside 1..", maxSide, " pixels per side and 1..4 channels");
  Image8 im;
  im.width = spec.width;
  im.height = spec.height;
  im.channels = spec.nchannels;
  im.px.resize(size_t(im.width) * size_t(im.height) * size_t(im.channels));
  if (!in->read_image(0, 0, 0, im.channels, OIIO::TypeDesc::UINT8, im.px.data())) fail("image '", path, "': ", in->geterror());
  in->close();
  return im;
}

// OpenEXR 3.1 allocates an attribute's declared size before reading it (a 60-byte file can ask for
// gigabytes); hvr walks the header first and refuses sizes beyond the file.
static void checkExrHeader(const std::string& path) {
  const std::vector<uint8_t> b = readFileBytes(path, size_t(4) << 30);
  if (b.size() < 8 || b[0] != 0x76 || b[1] != 0x2f || b[2] != 0x31 || b[3] != 0x01) fail("EXR '", path, "': not an OpenEXR file");
  const bool multipart = (b[5] & 0x10) != 0;
  const size_t maxName = (b[5] & 0x04) ? 255 : 31;  // OpenEXR's limit: 31 bytes unless the long-names flag is set
  size_t p = 8;
  auto cstr = [&](const char* what) {
    const size_t start = p;
    while (p < b.size() && b[p] != 0 && p - start <= maxName) ++p;
    if (p >= b.size() || b[p] != 0)
      fail("EXR '", path, "': header ", what, " at byte ", start, " is not a terminated name of at most ", maxName, " bytes");
    ++p;
    return p - start - 1;
  };
  for (int part = 0; part < 4096; ++part) {
    for (int attr = 0;; ++attr) {
      if (attr > 10000) fail("EXR '", path, "': more than 10000 header attributes");
      if (cstr("attribute name") == 0) break;  // end of this header
      const size_t typeStart = p;
      cstr("attribute type");
      if (p + 4 > b.size()) fail("EXR '", path, "': header truncated");
      int32_t n;
      std::memcpy(&n, b.data() + p, 4);
      p += 4;
      if (n < 0 || size_t(n) > b.size() - p)
        fail("EXR '", path, "': header attribute at byte ", p - 4, " declares ", n, " bytes, only ", b.size() - p, " remain");
      // OpenEXR reads fixed-size types and channel lists by their structure, not by the declared size;
      // a size that disagrees would make its reader continue mid-value (and allocate what garbage says).
      static const std::pair<const char*, int> fixed[] = {
          {"int", 4},      {"float", 4},     {"double", 8},   {"box2i", 16},   {"box2f", 16},       {"v2i", 8},
          {"v2f", 8},      {"v2d", 16},      {"v3i", 12},     {"v3f", 12},     {"v3d", 24},         {"m33f", 36},
          {"m44f", 64},    {"m33d", 72},     {"m44d", 128},   {"compression", 1}, {"lineOrder", 1}, {"envmap", 1},
          {"deepImageState", 1}, {"chromaticities", 32}, {"rational", 8}, {"timecode", 8}, {"keycode", 28}, {"tiledesc", 9}};
      const std::string type(reinterpret_cast<const char*>(b.data()) + typeStart);
      for (auto& [t, sz] : fixed)
        if (type == t && n != sz) fail("EXR '", path, "': header attribute of type ", type, " declares ", n, " bytes, expected ", sz);
      if (type == "chlist") {
        size_t q = p;
        const size_t end = p + size_t(n);
        while (true) {
          const size_t s0 = q;
          while (q < end && b[q] != 0 && q - s0 <= maxName) ++q;
          if (q >= end || b[q] != 0) fail("EXR '", path, "': channel list entry at byte ", s0, " is not a terminated name inside the attribute");
          const bool last = q == s0;
          ++q;
          if (last) break;
          q += 16;  // pixel type, pLinear + reserved, x and y sampling
          if (q > end) fail("EXR '", path, "': channel list runs past its declared ", n, " bytes");
        }
        if (q != end) fail("EXR '", path, "': channel list is ", q - p, " bytes, its attribute declares ", n);
      }
      p += size_t(n);
    }
    if (!multipart || (p < b.size() && b[p] == 0)) return;
  }
  fail("EXR '", path, "': more than 4096 parts");
}

Image readExr(const std::string& path) {
  checkExrHeader(path);
  Imf::InputFile in(path.c_str());
  auto dw = in.header().dataWindow();
  Image img;
  const int64_t w = int64_t(dw.max.x) - dw.min.x + 1, h = int64_t(dw.max.y) - dw.min.y + 1;
  if (w < 1 || h < 1 || w > kMaxImageSide || h > kMaxImageSide)
    fail("EXR '", path, "': data window ", w, "x", h, " outside 1..", kMaxImageSide, " pixels per side");
  int nch = 0;
  for (auto it = in.header().channels().begin(); it != in.header().channels().end(); ++it) ++nch;
  if (nch > 256) fail("EXR '", path, "': ", nch, " channels, more than 256");
  img.width = int(w);
  img.height = int(h);
  Imf::FrameBuffer fb;
  const size_t n = size_t(img.width) * size_t(img.height);
  for (auto it = in.header().channels().begin(); it != in.header().channels().end(); ++it) {
    Channel c;
    c.name = it.name();
    c.type = it.channel().type == Imf::UINT ? PixelType::UInt : (it.channel().type == Imf::HALF ? PixelType::Half : PixelType::Float);
    img.channels.push_back(std::move(c));
  }
  for (auto& c : img.channels) {
    if (c.type == PixelType::UInt) {
      c.idata.assign(n, 0);
      fb.insert(c.name, Imf::Slice(Imf::UINT, reinterpret_cast<char*>(c.idata.data()), 4, 4 * size_t(img.width)));
    } else {
      c.data.assign(n, 0.f);
      fb.insert(c.name, Imf::Slice(Imf::FLOAT, reinterpret_cast<char*>(c.data.data()), 4, 4 * size_t(img.width)));
    }
  }
  in.setFrameBuffer(fb);
  in.readPixels(dw.min.y, dw.max.y);
  for (auto it = in.header().begin(); it != in.header().end(); ++it) {
    std::string name = it.name();
    if (name.rfind("hvr/", 0) == 0)
      if (auto* s = dynamic_cast<const Imf::StringAttribute*>(&it.attribute())) img.attributes[name.substr(4)] = s->value();
  }
  return img;
}

}  // namespace hvr
