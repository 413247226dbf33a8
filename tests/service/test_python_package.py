#!/usr/bin/python3
"""The Python client package (clients/python, hvr_client) against a real hvr-server: installed with pip
(offline, --no-build-isolation: its stubs generated from proto/ at build time), it renders a frame whose
decoded layers equal, value for value, the same request made by `hvr render --server` (EXR read by the
package's own reader), and its sequence, live, appearance and error paths behave as documented.

Usage: test_python_package.py SRC BIN AVATAR"""
import json
import os
import shutil
import subprocess
import sys

src, bin_dir, avatar = sys.argv[1:4]
sys.path.insert(0, os.path.join(src, "tests", "service"))
from common import service_test, start_server, stop  # noqa: E402

work, avatars, check = service_test("hvr-pkg-", avatar)
site = os.path.join(work, "site")
r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-build-isolation", "--no-deps", "--no-index", "--target", site,
                    os.path.join(src, "clients", "python")], capture_output=True, text=True)
check(r.returncode == 0, "pip install ./clients/python (offline) " + r.stderr.strip()[-300:])
sys.path.insert(0, site)
import numpy as np  # noqa: E402
from hvr_client import Client, HvrError, read_exr  # noqa: E402
from hvr_client.exr import layers as to_layers  # noqa: E402

proc, addr, log = start_server(bin_dir, avatars)
pose = {"hand_pose": [0.05 * (i % 5) for i in range(45)], "global_orient": [0.1, 1.5, 0.1]}
try:
    c = Client(addr)
    check([a["name"] for a in c.avatars()] == ["synth"], "avatars() lists the served avatar")
    f = c.render("synth", pose, size=24, seed=3)
    rgba = f.layers.get("rgba")
    check(rgba is not None and rgba.shape == (24, 24, 4) and rgba.dtype == np.float32, f"render(): rgba (24, 24, 4) float32 ({f})")
    check(set(f.layers) >= {"rgba", "albedo", "illum", "depth", "normal"}, "every default layer decoded")
    check(f.header["width"] == 24 and f.header["samples"] > 0, "the header as a dict")
    check(json.loads(f.attributes["hvr/pose"])["hand_pose"][1] == np.float32(0.05), "the EXR's hvr/pose attribute")
    # The same request through the CLI, read back by the package's EXR reader: the same values.
    pf = os.path.join(work, "pose.json")
    json.dump(pose, open(pf, "w"))
    out = os.path.join(work, "cli.exr")
    subprocess.run([os.path.join(bin_dir, "client", "hvr"), "render", "--server", addr, "--avatar", "synth", "--pose", pf, "--size", "24",
                    "--seed", "3", "--sampling", "fast", "--encoding", "none", "--out", out], check=True, capture_output=True)
    cli = to_layers(read_exr(open(out, "rb").read())[0])
    check(all(np.array_equal(cli[k], f.layers[k], equal_nan=True) for k in f.layers), "layers equal to hvr render --server's, value for value")
    try:
        c.render("nope", pose, size=16)
        check(False, "an unknown avatar raises")
    except HvrError as e:
        check(e.code == "NOT_FOUND" and "synth" in e.message, f"HvrError carries the code and the message ({e})")
    seq = list(c.sequence("synth", [pose, dict(pose, global_orient=[0, 1, 0])], size=16))
    check([s.header["index"] for s in seq] == [0, 1] and all(s.layers["rgba"].shape == (16, 16, 4) for s in seq), "sequence(): two frames in order")
    each = list(c.sequence("synth", [pose, dict(pose, global_orient=[0, 1, 0])], size=16, framing="each"))
    check(seq[0].header["index"] == 0 and len(each) == 2, "sequence(framing='each'): two frames")
    glb, mh = c.mesh("synth", pose, resolution=16)
    check(glb[:4] == b"glTF" and mh["encoded_bytes"] == len(glb) and mh["format"] == "glb", f"mesh(): glTF binary bytes and their header ({mh})")
    live = list(c.live("synth", [pose, pose], size=32, preview=2))
    check(any(x.header["preview"] for x in live) and not live[-1].header["preview"] and live[-1].layers["rgba"].shape == (32, 32, 4),
          "live(): previews at 1/2, then the full frame of the last pose")
    app = c.create_appearance("synth", {"light_scale": 1.5})
    check(any(a["id"] == app for a in c.appearances("synth")), "appearances() lists the new one")
    lit = c.render("synth", pose, size=24, seed=3, appearance=app)
    fg = f.layers["illum"] > 1e-3
    check(fg.any() and np.allclose(lit.layers["illum"][fg], 1.5 * f.layers["illum"][fg], rtol=1e-5), "an appearance's light x1.5 scales the illumination")
    c.delete_appearance(app)
    try:
        c.get_appearance(app)
        check(False, "a deleted appearance is gone")
    except HvrError as e:
        check(e.code == "NOT_FOUND", "a deleted appearance is NOT_FOUND")
    try:
        c.render("synth", {"hand_pose": [0] * 45, "convention": "mean"})
        check(False, "a mean-relative pose is refused")
    except ValueError:
        check(True, "a mean-relative pose is refused before the call")
    c.close()
finally:
    stop(proc)
shutil.rmtree(work, ignore_errors=True)
check.exit()
