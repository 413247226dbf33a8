#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "core/metrics.h"

using namespace hvr;

namespace {
RgbImage randomImage(int w, int h, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> U(0.f, 1.f);
  RgbImage img{w, h, std::vector<float>(size_t(w) * h * 3)};
  for (auto& v : img.rgb) v = U(rng);
  return img;
}
// Direct (non-separable) SSIM: the slow reference for the separable implementation.
double ssimDirect(const RgbImage& a, const RgbImage& b) {
  double g[11][11], gs = 0;
  for (int i = 0; i < 11; ++i)
    for (int j = 0; j < 11; ++j) gs += g[i][j] = std::exp(-double((i - 5) * (i - 5) + (j - 5) * (j - 5)) / 4.5);
  double total = 0;
  for (int c = 0; c < 3; ++c) {
    double sum = 0;
    for (int y = 0; y + 11 <= a.height; ++y)
      for (int x = 0; x + 11 <= a.width; ++x) {
        double m1 = 0, m2 = 0, s11 = 0, s22 = 0, s12 = 0;
        for (int i = 0; i < 11; ++i)
          for (int j = 0; j < 11; ++j) {
            const double w = g[i][j] / gs;
            const size_t p = (size_t(y + i) * size_t(a.width) + size_t(x + j)) * 3 + size_t(c);
            m1 += w * a.rgb[p]; m2 += w * b.rgb[p];
            s11 += w * a.rgb[p] * a.rgb[p]; s22 += w * b.rgb[p] * b.rgb[p]; s12 += w * a.rgb[p] * b.rgb[p];
          }
        s11 -= m1 * m1; s22 -= m2 * m2; s12 -= m1 * m2;
        sum += ((2 * m1 * m2 + 1e-4) * (2 * s12 + 9e-4)) / ((m1 * m1 + m2 * m2 + 1e-4) * (s11 + s22 + 9e-4));
      }
    total += sum / double((a.width - 10) * (a.height - 10));
  }
  return total / 3;
}
}  // namespace

TEST(Metrics, PsnrAnalyticAndQuantisation) {
  RgbImage a{16, 16, std::vector<float>(16 * 16 * 3, 0.5f)}, b = a;
  for (auto& v : b.rgb) v += 0.1f;
  EXPECT_NEAR(psnr(a, b), 20.0, 1e-4);  // 20 log10(1 / 0.1)
  EXPECT_EQ(psnr(a, a), 100.0);
  RgbImage q = quantize8(RgbImage{1, 1, {0.999f, 1.7f, -0.2f}});
  EXPECT_FLOAT_EQ(q.rgb[0], 254.f / 255.f);  // truncation, as numpy's astype(uint8)
  EXPECT_FLOAT_EQ(q.rgb[1], 1.f);
  EXPECT_FLOAT_EQ(q.rgb[2], 0.f);
}

TEST(Metrics, SsimMatchesTheDirectWindowedReference) {
  RgbImage a = randomImage(40, 33, 1), b = a;
  std::mt19937 rng(2);
  std::normal_distribution<float> N(0.f, 0.1f);
  for (auto& v : b.rgb) v = std::clamp(v + N(rng), 0.f, 1.f);
  EXPECT_NEAR(ssim(a, b), ssimDirect(a, b), 1e-9);
  EXPECT_NEAR(ssim(a, a), 1.0, 1e-12);
  EXPECT_LT(ssim(a, b), 0.95);
  EXPECT_THROW(ssim(a, randomImage(10, 10, 3)), std::exception);
}
