#include <gtest/gtest.h>

#include <ImfChannelList.h>
#include <ImfFrameBuffer.h>
#include <ImfHeader.h>
#include <ImfOutputFile.h>
#include <half.h>
#include <png.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <filesystem>
#include <random>

#include "core/base/error.h"
#include "core/image/image_io.h"
#include "core/image/metrics.h"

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
    for (int j = 0; j < 11; ++j)
      gs += g[i][j] = std::exp(-double((i - 5) * (i - 5) + (j - 5) * (j - 5)) / 4.5);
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
            m1 += w * a.rgb[p];
            m2 += w * b.rgb[p];
            s11 += w * a.rgb[p] * a.rgb[p];
            s22 += w * b.rgb[p] * b.rgb[p];
            s12 += w * a.rgb[p] * b.rgb[p];
          }
        s11 -= m1 * m1;
        s22 -= m2 * m2;
        s12 -= m1 * m2;
        sum += ((2 * m1 * m2 + 1e-4) * (2 * s12 + 9e-4)) /
               ((m1 * m1 + m2 * m2 + 1e-4) * (s11 + s22 + 9e-4));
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

// The 8-bit codecs (libpng, TurboJPEG) that hvr eval / prepare / synth read and write: PNG round
// trips exactly for 1-4 channels, a 16-bit PNG keeps its code values scaled to 8 bits (round(v *
// 255 / 65535), no gamma), JPEG (quality 95) of a smooth gradient stays within 3 code values,
// readRgb scales by 1/255, and what is not PNG or JPEG is refused by name.
TEST(ImageCodecs, PngAndJpegRoundTripsAndOtherFormatsAreRefused) {
  const auto dir =
      std::filesystem::temp_directory_path() / ("hvr_codecs_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const int W = 37, H = 23;
  for (int ch = 1; ch <= 4; ++ch) {
    std::vector<uint8_t> px(size_t(W) * H * ch);
    for (size_t i = 0; i < px.size(); ++i) px[i] = uint8_t((i * 37 + i / 7) % 256);
    const std::string p = (dir / ("c" + std::to_string(ch) + ".png")).string();
    writeImage8(p, W, H, ch, px.data());
    const Image8 back = readImage8(p);
    EXPECT_EQ(back.width, W);
    EXPECT_EQ(back.height, H);
    ASSERT_EQ(back.channels, ch);
    EXPECT_EQ(back.px, px) << ch << " channels";
  }
  {  // 16 bits per channel, written through libpng's linear format (no alpha: no association)
    std::vector<uint16_t> w16(size_t(W) * H * 3);
    for (size_t i = 0; i < w16.size(); ++i) w16[i] = uint16_t((i * 2749u) % 65536u);
    png_image im;
    std::memset(&im, 0, sizeof im);
    im.version = PNG_IMAGE_VERSION;
    im.width = W;
    im.height = H;
    im.format = PNG_FORMAT_LINEAR_RGB;
    const std::string p = (dir / "w16.png").string();
    ASSERT_TRUE(png_image_write_to_file(&im, p.c_str(), 0, w16.data(), 0, nullptr)) << im.message;
    const Image8 back = readImage8(p);
    ASSERT_EQ(back.channels, 3);
    int worst = 0;
    for (size_t i = 0; i < w16.size(); ++i)
      worst =
          std::max(worst, std::abs(int(back.px[i]) - int(std::lround(w16[i] * 255.0 / 65535.0))));
    EXPECT_LE(worst, 0);
  }
  {
    std::vector<uint8_t> px(size_t(W) * H * 3);
    for (int y = 0; y < H; ++y)
      for (int x = 0; x < W; ++x)
        for (int c = 0; c < 3; ++c)
          px[(size_t(y) * W + x) * 3 + c] = uint8_t(40 + 3 * x + 2 * y + 20 * c);
    const std::string p = (dir / "g.jpg").string();
    writeImage8(p, W, H, 3, px.data());
    const Image8 back = readImage8(p);
    ASSERT_EQ(back.channels, 3);
    int worst = 0;
    for (size_t i = 0; i < px.size(); ++i)
      worst = std::max(worst, std::abs(int(back.px[i]) - int(px[i])));
    EXPECT_LE(worst, 3);
    const RgbImage f = readRgb(p);
    ASSERT_EQ(f.rgb.size(), px.size());
    EXPECT_FLOAT_EQ(f.rgb[5], back.px[5] / 255.f);
  }
  const std::string tif = (dir / "x.tif").string();
  {
    std::FILE* f = std::fopen(tif.c_str(), "wb");
    std::fputs("II*\0 not really", f);
    std::fclose(f);
  }
  try {
    readImage8(tif);
    ADD_FAILURE() << "a TIFF was read";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("not a PNG or JPEG"), std::string::npos) << e.what();
  }
  std::vector<uint8_t> one(3, 7);
  EXPECT_THROW(writeImage8((dir / "x.bmp").string(), 1, 1, 3, one.data()), Error);
  std::filesystem::remove_all(dir);
}

// An EXR whose data window does not start at (0, 0) (legal, and what the image fuzzer's corrupted
// heap led to): readExr reads its pixels into the image, not past the end of its buffers (OpenEXR
// addresses slices in absolute pixel coordinates). encodeExr compresses line blocks on OpenEXR's
// thread pool and writes them in order: the same bytes for one block in flight or many, for every
// compression; and they read back exactly.
TEST(ImageCodecs, ExrBytesDoNotDependOnTheEncodingThreads) {
  Image img;
  img.width = 96;
  img.height = 80;
  const size_t n = size_t(img.width) * size_t(img.height);
  for (const char* name : {"A", "B", "G", "R", "Z"}) {
    Channel& c = img.add(name, name[0] == 'Z' ? PixelType::Float : PixelType::Half);
    for (size_t i = 0; i < n; ++i) {
      const float x = float(i % size_t(img.width)), y = float(i / size_t(img.width));
      const bool fg = (x - 48) * (x - 48) + (y - 40) * (y - 40) <
                      900;  // a disc on a flat background, like a frame
      c.data[i] =
          fg ? 0.25f + 0.5f * std::sin(0.1f * x + 0.07f * y + float(name[0])) * std::cos(0.13f * y)
             : 0.f;
    }
  }
  for (ExrCompression comp :
       {ExrCompression::Zip, ExrCompression::Piz, ExrCompression::None, ExrCompression::Dwaa}) {
    const std::vector<uint8_t> one = encodeExr(img, comp, 1), pool = encodeExr(img, comp);
    EXPECT_EQ(one, pool) << int(comp);
    EXPECT_EQ(encodeExr(img, comp), pool) << int(comp);
  }
  const std::string path = ::testing::TempDir() + "/threads.exr";
  writeExr(path, img);
  const Image back = readExr(path);
  for (const Channel& c : img.channels) {
    const Channel* b = back.find(c.name);
    ASSERT_NE(b, nullptr) << c.name;
    for (size_t i = 0; i < n; ++i)
      ASSERT_EQ(b->data[i], c.type == PixelType::Half ? float(half(c.data[i])) : c.data[i])
          << c.name << " " << i;
  }
}

TEST(ImageCodecs, ExrWithAnOffsetDataWindowReadsItsPixels) {
  const auto path =
      std::filesystem::temp_directory_path() / ("hvr_dw_" + std::to_string(::getpid()) + ".exr");
  const int W = 5, H = 3;
  const Imath::Box2i dw(Imath::V2i(3000, 2000), Imath::V2i(3000 + W - 1, 2000 + H - 1));
  std::vector<float> px(size_t(W) * H);
  for (size_t i = 0; i < px.size(); ++i) px[i] = 0.25f + float(i);
  {
    Imf::Header h(dw, dw);
    h.channels().insert("R", Imf::Channel(Imf::FLOAT));
    Imf::FrameBuffer fb;
    fb.insert("R", Imf::Slice::Make(Imf::FLOAT, px.data(), dw, sizeof(float), sizeof(float) * W));
    Imf::OutputFile out(path.c_str(), h);
    out.setFrameBuffer(fb);
    out.writePixels(H);
  }
  const Image img = readExr(path.string());
  ASSERT_EQ(img.width, W);
  ASSERT_EQ(img.height, H);
  const Channel* r = img.find("R");
  ASSERT_NE(r, nullptr);
  EXPECT_EQ(r->data, px);
  std::filesystem::remove(path);
}
