// Frame buffers and their encodings: multi-layer OpenEXR (named channels "layer.C") and 8-bit PNG.
#pragma once
#include <cstdint>
#include <map>
#include <string>
#include <utility>
#include <vector>

#include "core/base/types.h"

namespace hvr {

enum class PixelType { Half, Float, UInt };
enum class ExrCompression { None, Zip, Piz, Dwaa };
bool parseCompression(const std::string& s, ExrCompression* out);

struct Channel {
  std::string name;
  PixelType type = PixelType::Half;
  std::vector<float> data;      // Half / Float channels
  std::vector<uint32_t> idata;  // UInt channels
};

// Pixels (width x height, stride values each, row-major) mirrored left-right in place: x <-> width
// - 1 - x.
template <class T>
void flipLeftRight(std::vector<T>* v, int width, int height, int stride) {
  for (int y = 0; y < height; ++y)
    for (int x = 0; x < width / 2; ++x)
      for (int c = 0; c < stride; ++c)
        std::swap(
            (*v)[(size_t(y) * size_t(width) + size_t(x)) * size_t(stride) + size_t(c)],
            (*v)[(size_t(y) * size_t(width) + size_t(width - 1 - x)) * size_t(stride) + size_t(c)]);
}

// sRGB's transfer (IEC 61966-2-1): code value <-> linear light, both in [0, 1] (extended beyond by
// the same curve mirrored for negatives, linear above 1 as the curve's continuation is not
// defined).
float linearFromSrgb(float code);
float srgbFromLinear(float linear);

// The value of Image::attributes["colour"] for images whose R, G, B (and albedo) hold linear light
// with Rec.709 / sRGB primaries (hvr's renders: the network's sRGB-coded output decoded). encodeExr
// writes the matching OpenEXR chromaticities; encodePng sRGB-encodes such images' R, G, B.
extern const char* const kLinearRec709;
bool isLinearColour(const struct Image& img);

// hvr's colour rule, in one place (docs/formats.md "Colour"). The network's colours c are sRGB code
// values composited over black, i.e. premultiplied by alpha a; an image carries linear light,
// premultiplied too (a decode(c / a)), unless Image::attributes["alpha"] says it is an opaque
// composite over a coloured background, where each value is converted on its own (decode(c)).
// premultipliedColour: the image is linear and premultiplied (not an opaque composite).
bool premultipliedColour(const struct Image& img);
// code -> linear (the film), linear -> code (evaluation against 8-bit ground truth), and linear ->
// straight code clamped to [0, 1] (the PNG preview: encode(v / a)). a <= 0 (or an opaque composite,
// premultiplied false) converts the value on its own.
inline float linearFromCode(float c, float a, bool premultiplied) {
  return premultiplied && a > 0.f ? a * linearFromSrgb(c / a) : linearFromSrgb(c);
}
inline float codeFromLinear(float v, float a, bool premultiplied) {
  return premultiplied && a > 0.f ? a * srgbFromLinear(v / a) : srgbFromLinear(v);
}
float straightCodeFromLinear(float v, float a, bool premultiplied);

struct Image {
  int width = 0, height = 0;
  std::vector<Channel> channels;
  std::map<std::string, std::string> attributes;  // written as string attributes "hvr/<key>"
  bool hasCamera = false;
  Mat4f worldToCamera = Mat4f::Identity();
  Mat4f worldToNDC = Mat4f::Identity();

  Channel& add(const std::string& name, PixelType type);
  const Channel* find(const std::string& name) const;
};

// EXR bytes. ZIP is hvr's default: its frames are mostly flat background, where ZIP is smaller and
// faster than PIZ (the README demo frame 371 vs 473 KB; 128x128 live frames 157 vs 190 KB, 5.2
// vs 10.1 ms on one thread). Line blocks are compressed on OpenEXR's thread pool (min(cores, 4)
// threads; `threads` > 0 caps the blocks in flight) and written in order, so the bytes do not
// depend on it.
std::vector<uint8_t> encodeExr(const Image& img, ExrCompression c = ExrCompression::Zip,
                               int threads = 0);
void writeExr(const std::string& path, const Image& img,
              ExrCompression c = ExrCompression::Zip);  // atomic
// RGBA preview from channels R,G,B,A (clipped to [0,1], 8 bits), atomic.
// 8-bit RGBA PNG of R, G, B, A (clamped to [0, 1]), encoded in memory; writePng writes it
// atomically. A linear-colour image (isLinearColour) is premultiplied by A, as EXR is (unless
// attributes["alpha"] says the colours are an opaque composite): the PNG holds straight colours,
// sRGB-encoded, encode(R / A); other images' values as they are.
std::vector<uint8_t> encodePng(const Image& img);
void writePng(const std::string& path, const Image& img);
// 8-bit PNG (1-4 channels) of interleaved rows, encoded in memory.
std::vector<uint8_t> encodePng8(int width, int height, int channels, const uint8_t* px);
// 8-bit image as PNG (.png, 1-4 channels) or JPEG (.jpg/.jpeg, 1 or 3 channels, quality 95) by the
// path's extension, interleaved rows, written atomically.
void writeImage8(const std::string& path, int width, int height, int channels, const uint8_t* px);
struct Image8 {
  int width = 0, height = 0, channels = 0;
  std::vector<uint8_t> px;  // interleaved rows
  uint8_t at(int x, int y, int c) const {
    return px[(size_t(y) * size_t(width) + size_t(x)) * size_t(channels) +
              size_t(c < channels ? c : channels - 1)];
  }
};
// Reads a PNG (8 or 16 bits, kept as code values scaled to 8 bits) or JPEG (grey or colour) by its
// magic bytes; refuses other formats, sides above maxSide and more than 4 channels.
Image8 readImage8(const std::string& path, int maxSide = 8192);
// Reads every channel of an EXR file as floats (tests, tools).
Image readExr(const std::string& path);

struct Camera;
// The worldToCamera / worldToNDC attributes (OpenEXR's standard ones) of an image rendered with
// `cam`.
void setCameraAttributes(const Camera& cam, Image* img);

}  // namespace hvr
