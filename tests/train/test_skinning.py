#!/usr/bin/python3
"""Smoke test of the skinning-weight optimisation: a few steps lower the held-out energy, the weights
stay on the simplex, and hvr imports the result as an lbs_weights.pth. Usage: test_skinning.py SRC BIN HD_HAND"""
import os
import subprocess
import sys
import tempfile

import torch

src, bin_dir, hd = sys.argv[1:4]
sys.argv = ["skinning_opt.py", os.path.join(src, "assets/hands/webxr_right.hand.safetensors"), hd,
            os.path.join(tempfile.mkdtemp(), "lbs_weights.pth"), "--steps", "15", "--batch", "4"]
out = sys.argv[3]
from hvrtools.skinning_opt import main  # noqa: E402

e0, e1, _, _ = main()
W = torch.load(out)
ok = True
ok &= e1 < e0
ok &= bool((W >= 0).all()) and bool((W <= 1).all()) and float((W.sum(1) - 1).abs().max()) < 1e-5
r = subprocess.run([os.path.join(bin_dir, "client", "hvr"), "import", "official", "--lbs-weights", out, "--hand",
                    os.path.join(src, "assets/hands/webxr_right.hand.safetensors"), "-o", out + ".hand.safetensors"], capture_output=True, text=True)
ok &= r.returncode == 0
print(("ok" if ok else "FAIL") + f": energy {e0:.6f} -> {e1:.6f}, simplex, import rc {r.returncode} {r.stdout.strip()} {r.stderr.strip()}")
sys.exit(0 if ok else 1)
