#!/usr/bin/env python3
"""Coefficients of kernels/mlp.cpp's AVX-512 softplus(beta=100) table: log1p(exp(-a)) for a in [0, 20) in
32 intervals of width 0.625, a degree-6 polynomial in the local coordinate on each (least squares at 200
Chebyshev nodes, double precision), printed as the C++ initialiser kSoftplusTab[7][32] (coefficient j
of every interval per row) together with the worst f32 Horner error against the double function.
   /usr/bin/python3 tools/fit_softplus_table.py
"""
import numpy as np

import sys
W, N = 0.625, 32
DEG = int(sys.argv[1]) if len(sys.argv) > 1 else 6


def g(a):
    return np.log1p(np.exp(-a))


def main():
    tabs, worst = [], 0.0
    k = np.arange(200)
    u = (W / 2) * (1 - np.cos((2 * k + 1) * np.pi / 400))
    uu = np.linspace(0, W, 20001).astype(np.float32)
    for i in range(N):
        a0 = i * W
        c = np.polyfit(u, g(a0 + u), DEG)[::-1].astype(np.float32)
        p = np.full_like(uu, c[DEG])
        for j in range(DEG - 1, -1, -1):
            p = (p * uu + c[j]).astype(np.float32)
        worst = max(worst, float(np.max(np.abs(p.astype(np.float64) - g(a0 + uu.astype(np.float64))))))
        tabs.append(c)
    t = np.array(tabs)
    for j in range(DEG + 1):
        print("    {" + ", ".join("%.9ef" % v for v in t[:, j]) + "},")
    print("// worst |error| on log1p(exp(-a)): %.2e" % worst)


if __name__ == "__main__":
    main()
