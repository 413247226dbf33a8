"""Image metrics, once for every tool: PSNR and SSIM as reference section 10.4 computes them (hvr eval
and core/image/metrics are the C++ side of the same definitions)."""
import math

import torch
import torch.nn.functional as F


def psnr(a, b):
    """-10 log10(MSE) in dB of two tensors of values in [0, 1] (1e-12 keeps identical inputs finite)."""
    return -10 * math.log10(float(((a - b) ** 2).mean()) + 1e-12)


def ssim(a, b):
    """Reference 10.4: 11x11 Gaussian window (sigma 1.5) per channel, valid convolution, C1 = 0.01^2,
    C2 = 0.03^2, mean of the map. a, b: (H, W, 3) in [0, 1]."""
    g = torch.exp(-((torch.arange(11, dtype=torch.float64) - 5) ** 2) / (2 * 1.5 ** 2))
    g = (g / g.sum())
    win = (g[:, None] * g[None, :])[None, None].expand(3, 1, 11, 11)
    x, y = (t.double().permute(2, 0, 1)[None] for t in (a, b))
    f = lambda t: F.conv2d(t, win, groups=3)  # noqa: E731
    mx, my = f(x), f(y)
    sxx, syy, sxy = f(x * x) - mx ** 2, f(y * y) - my ** 2, f(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (sxx + syy + c2))
    return float(m.mean())
