// Image metrics of the reference evaluation (handavatar-reference.md 10.4): both images quantised
// to 8 bits (clip to [0,1], x255, truncated as numpy's astype(uint8)) and back to [0,1]; PSNR over
// all pixels and channels; SSIM with an 11x11 Gaussian window (sigma 1.5), valid convolution, C1 =
// 0.01^2, C2 = 0.03^2, per channel, mean of the map.
#pragma once
#include <string>
#include <vector>

namespace hvr {

struct RgbImage {
  int width = 0, height = 0;
  std::vector<float> rgb;  // H*W*3
};

RgbImage quantize8(const RgbImage& img);
double psnr(const RgbImage& a, const RgbImage& b);  // capped at 100 dB for identical images
// The same on two float buffers of equal length, without quantisation (fast vs reference renders).
double psnr(const std::vector<float>& a, const std::vector<float>& b);
double ssim(const RgbImage& a, const RgbImage& b);

// Reads R,G,B of an EXR, or an 8-bit PNG/JPEG (via OpenImageIO); alpha-free.
RgbImage readRgb(const std::string& path);

}  // namespace hvr
