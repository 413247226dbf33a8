#include "core/image/metrics.h"

#include <algorithm>
#include <cmath>

#include "core/base/error.h"
#include "core/image/image_io.h"

namespace hvr {

namespace {
void sameSize(const RgbImage& a, const RgbImage& b) {
  if (a.width != b.width || a.height != b.height || a.rgb.size() != b.rgb.size())
    fail("metrics: images are ", a.width, "x", a.height, " and ", b.width, "x", b.height,
         ", expected the same size");
}
}  // namespace

RgbImage quantize8(const RgbImage& img) {
  RgbImage q = img;
  for (float& v : q.rgb)
    v = float(int(255.f * std::clamp(std::isfinite(v) ? v : 0.f, 0.f, 1.f))) / 255.f;
  return q;
}

double psnr(const RgbImage& a, const RgbImage& b) {
  sameSize(a, b);
  return psnr(a.rgb, b.rgb);
}

double psnr(const std::vector<float>& a, const std::vector<float>& b) {
  if (a.size() != b.size()) fail("metrics: PSNR of ", a.size(), " against ", b.size(), " values");
  double se = 0;
  for (size_t i = 0; i < a.size(); ++i) se += (double(a[i]) - b[i]) * (double(a[i]) - b[i]);
  const double mse = se / double(std::max<size_t>(a.size(), 1));
  return mse <= 1e-10 ? 100.0 : 20.0 * std::log10(1.0 / std::sqrt(mse));
}

double ssim(const RgbImage& a, const RgbImage& b) {
  sameSize(a, b);
  constexpr int K = 11;
  const int W = a.width, H = a.height;
  if (W < K || H < K) fail("metrics: SSIM needs images of at least 11x11, got ", W, "x", H);
  double g[K], gs = 0;
  for (int i = 0; i < K; ++i) gs += g[i] = std::exp(-double((i - 5) * (i - 5)) / (2 * 1.5 * 1.5));
  for (double& v : g) v /= gs;
  const double C1 = 0.01 * 0.01, C2 = 0.03 * 0.03;
  const int OW = W - K + 1, OH = H - K + 1;
  double total = 0;
  // Separable valid filtering of x, y, x^2, y^2, xy per channel.
  std::vector<double> rows(size_t(H) * OW * 5), cols(size_t(OH) * OW * 5);
  for (int c = 0; c < 3; ++c) {
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < OW; ++x) {
        double s[5] = {0, 0, 0, 0, 0};
        for (int k = 0; k < K; ++k) {
          const size_t p = (size_t(y) * W + size_t(x + k)) * 3 + size_t(c);
          const double u = a.rgb[p], v = b.rgb[p];
          s[0] += g[k] * u;
          s[1] += g[k] * v;
          s[2] += g[k] * u * u;
          s[3] += g[k] * v * v;
          s[4] += g[k] * u * v;
        }
        for (int m = 0; m < 5; ++m) rows[(size_t(y) * OW + size_t(x)) * 5 + size_t(m)] = s[m];
      }
    double sum = 0;
    for (int y = 0; y < OH; ++y)
      for (int x = 0; x < OW; ++x) {
        double s[5] = {0, 0, 0, 0, 0};
        for (int k = 0; k < K; ++k)
          for (int m = 0; m < 5; ++m)
            s[m] += g[k] * rows[(size_t(y + k) * OW + size_t(x)) * 5 + size_t(m)];
        const double mu1 = s[0], mu2 = s[1], s11 = s[2] - mu1 * mu1, s22 = s[3] - mu2 * mu2,
                     s12 = s[4] - mu1 * mu2;
        sum += ((2 * mu1 * mu2 + C1) * (2 * s12 + C2)) /
               ((mu1 * mu1 + mu2 * mu2 + C1) * (s11 + s22 + C2));
      }
    total += sum / double(OW * OH);
  }
  return total / 3.0;
}

RgbImage readRgb(const std::string& path) {
  RgbImage out;
  if (path.size() > 4 && path.substr(path.size() - 4) == ".exr") {
    Image img = readExr(path);
    const Channel *r = img.find("R"), *g = img.find("G"), *b = img.find("B");
    if (!r || !g || !b) fail(path, ": EXR without R, G, B channels");
    out.width = img.width;
    out.height = img.height;
    out.rgb.resize(size_t(img.width) * img.height * 3);
    // A linear render is compared in the code values the ground truth holds (the reference
    // evaluation's): the network's premultiplied code values, A x encode(R / A) (or encode(R) for
    // an opaque composite).
    const bool srgb = isLinearColour(img), pre = premultipliedColour(img);
    const Channel* a = pre ? img.find("A") : nullptr;
    for (size_t i = 0; i < r->data.size(); ++i) {
      const float al = a ? a->data[i] : 1.f;
      auto v = [&](float x) { return srgb ? codeFromLinear(x, al, a != nullptr) : x; };
      out.rgb[3 * i] = v(r->data[i]);
      out.rgb[3 * i + 1] = v(g->data[i]);
      out.rgb[3 * i + 2] = v(b->data[i]);
    }
    return out;
  }
  const Image8 im = readImage8(path);
  if (im.channels < 3) fail(path, ": ", im.channels, " channels, expected RGB");
  out.width = im.width;
  out.height = im.height;
  out.rgb.resize(size_t(im.width) * im.height * 3);
  for (size_t i = 0; i < size_t(im.width) * im.height; ++i)
    for (int c = 0; c < 3; ++c)
      out.rgb[3 * i + size_t(c)] = float(im.px[i * size_t(im.channels) + size_t(c)]) / 255.f;
  return out;
}

}  // namespace hvr
