#!/usr/bin/python3
"""Smoke test of avatar creation on a tiny synthetic video (4 + 2 frames, 32x32 crops):
  1. PairOF pre-training on one pose reaches occupancy IoU >= 0.45 on fresh points of that pose
     (from ~0.32 at initialisation; 150 steps, lr 3e-3, coord-init 20);
  2. hvr synth + hvr prepare write the cache; the trainer's compositing of the recorded samples with the
     initial SELF reproduces hvr's own render of the frame, made from the same records (max |d rgb| <= 1e-5);
  3. fit_avatar.py lowers its L1 loss over 60 steps; the exported (compact) avatar is read by hvr info and
     renders a frame with foreground and finite values.
Usage: test_fit_smoke.py SRC BIN HD_HAND"""
import os
import re
import subprocess
import sys
import tempfile

import numpy as np
import torch

src, bin_dir, hd_path = sys.argv[1:4]
sys.path.insert(0, os.path.join(src, "tests", "service"))
from common import Checks, must  # noqa: E402
from hvrtools import fit_avatar, pairof_pretrain as pp, st  # noqa: E402

hvr = os.path.join(bin_dir, "client", "hvr")
tools = os.path.join(src, "tools", "hvr-tools")
os.environ["HVR_BIN"] = hvr
base = os.path.join(src, "assets/hands/webxr_right.hand.safetensors")
tmp = tempfile.mkdtemp(prefix="hvr_fit_smoke_")
torch.set_num_threads(2)
check = Checks()
sh = must


root = os.path.join(tmp, "data")
sh(tools, "make_synthetic", base, root, "--train", "4", "--val", "2", "--size", "192",
   "--focal", "360")
sh(hvr, "synth", root, "--hand", hd_path, "--base", base, "--supersample", "1")

# 1. PairOF on one pose.
hd, _ = pp.load_hd(hd_path)
model = pp.new_model(hd, 0, coord_init=20.0)
faces = pp.sealed_faces(hd)
pose = pp.poses_from_annotations(os.path.join(root, "annotations", "train"))[:1]
pool = pp.make_pool(model, pose, 64, faces, 0)
fresh = pp.make_pool(model, pose, 64, faces, 5)
iou0 = pp.occupancy_iou(model, fresh)
hist = pp.train(model, pool, 150, 1024, lr=3e-3, log_every=150)
iou1 = pp.occupancy_iou(model, fresh)
check(iou1 >= 0.45 and iou1 > iou0, f"PairOF one-pose occupancy IoU {iou0:.3f} -> {iou1:.3f} (>= 0.45), mse {np.mean(hist[:10]):.4f} -> {np.mean(hist[-10:]):.4f}")
geo = os.path.join(tmp, "geometry.avatar.safetensors")
pp.save_avatar(model, geo, {"format": "hvr.avatar/1", "name": "smoke", "side": "right",
                            "distal_ids": str([int(i) for i in np.asarray(st.read(hd_path)[0]["tip_ids"])[[1, 2, 4, 3, 0]]])})

# 2. Cache and the trainer's compositing against hvr's render.
cache = os.path.join(tmp, "cache")
out = sh(hvr, "prepare", root, "--avatar", geo, "--base", base, "-o", cache, "--size", "32")
print(out.strip())
fr = fit_avatar.Frame(os.path.join(cache, "train", "frame_00000.safetensors"))
init_t, _ = st.read(geo)
self_net = fit_avatar.Self(init_t)
with torch.no_grad():
    rgb, _, _ = fit_avatar.composite(self_net, fr, np.arange(32 * 32), torch.zeros(3))
ref = torch.tensor(st.read(os.path.join(cache, "train", "frame_00000.safetensors"))[0]["render_rgb"]).view(-1, 3)
d = float((rgb - ref).abs().max())
check(d <= 1e-5 and float(fr.alpha.max()) > 0.5, f"trainer compositing vs hvr render: max |d rgb| {d:.2e} (<= 1e-5), max alpha {float(fr.alpha.max()):.3f}")

# 2b. Left hands (hvr prepare --hands left): the video's mirror image - images flipped, cameras, wrists,
# poses, bboxes and principal points mirrored, every annotation a left hand - caches as the right video.
# The crop convention u_crop = s (u - cx) + size / 2 is one pixel from mirror-symmetric, so the left
# cache's column x holds the right cache's column x + 1 (crops and hvr's render of the recorded samples).
import json  # noqa: E402
from PIL import Image  # noqa: E402
left = os.path.join(tmp, "data_left")
annr, annl = os.path.join(root, "annotations", "train"), os.path.join(left, "annotations", "train")
os.makedirs(annl)
S = np.diag([-1.0, 1.0, 1.0])
docs = {n: json.load(open(os.path.join(annr, f"InterHand2.6M_train_{n}.json"))) for n in ("data", "camera", "joint_3d", "MANO_NeuralAnnot")}
width = {im["id"]: im["width"] for im in docs["data"]["images"]}
for a in docs["data"]["annotations"]:
    x, y, w, h = a["bbox"]
    a["bbox"] = [width[a["image_id"]] - x - w, y, w, h]
    a["hand_type"] = "left"
for cap in docs["camera"].values():
    for c in cap["camrot"]:
        cap["camrot"][c] = (S @ np.array(cap["camrot"][c]) @ S).tolist()
        cap["campos"][c] = (S @ np.array(cap["campos"][c])).tolist()
        W = next(im["width"] for im in docs["data"]["images"] if im["camera"] == c)
        cap["princpt"][c] = [W - 1 - cap["princpt"][c][0], cap["princpt"][c][1]]
for cap in docs["joint_3d"].values():
    for fr in cap.values():
        fr["world_coord"][41] = (S @ np.array(fr["world_coord"][20])).tolist()
for cap in docs["MANO_NeuralAnnot"].values():
    for fr in cap.values():
        r = fr["right"]
        fr["left"] = dict(r, pose=[v if k % 3 == 0 else -v for k, v in enumerate(r["pose"])]) if r else None
        fr["right"] = None
for n, d in docs.items():
    json.dump(d, open(os.path.join(annl, f"InterHand2.6M_train_{n}.json"), "w"))
for sub in ("images", "masks_removeblack", "albedo", "shading", "palm"):
    for dirpath, _, files in os.walk(os.path.join(root, sub, "train")):
        for f in files:
            dst = os.path.join(left, os.path.relpath(os.path.join(dirpath, f), root))
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            Image.open(os.path.join(dirpath, f)).transpose(Image.FLIP_LEFT_RIGHT).save(dst)
cache_l = os.path.join(tmp, "cache_left")
sh(hvr, "prepare", left, "--avatar", geo, "--base", base, "-o", cache_l, "--size", "32", "--splits", "train", "--hands", "left")
worst = {"rgb": 0.0, "mask": 0.0, "render_rgb": 0.0}
for name in sorted(os.listdir(os.path.join(cache, "train"))):
    tr, _ = st.read(os.path.join(cache, "train", name))
    tl, ml = st.read(os.path.join(cache_l, "train", name))
    check(ml.get("side") == "left" and ml.get("mirrored") == "1", f"{name}: a left frame, cached mirrored")
    for k in worst:
        worst[k] = max(worst[k], float(np.abs(tl[k][:, :31] - tr[k][:, 1:]).max()))
check(worst["rgb"] <= 1e-5 and worst["mask"] == 0 and worst["render_rgb"] <= 1e-3,
      f"the left video caches as the right one, one column over: max |d| rgb {worst['rgb']:.1e}, mask {worst['mask']:.0f}, render {worst['render_rgb']:.1e}")

# 3. Fit, export, render.
final = os.path.join(tmp, "avatar.safetensors")
out = sh(tools, "fit_avatar", cache, "--init", geo, "-o", final, "--steps", "60", "--frames", "2",
         "--patch", "16", "--lr", "5e-3")
m = re.search(r"l1 ([0-9.]+) -> ([0-9.]+)", out)
check(m and float(m.group(2)) < float(m.group(1)), f"fit L1 {m.group(1)} -> {m.group(2)}" if m else "fit printed no loss")
info = sh(hvr, "info", final)
check("hvr.avatar/1" in info, "hvr info reads the exported avatar")
# The shadow edits' ground truth (hvr synth: the shading without a group's cast shadows): equal to the
# shading outside the cast shadows, never darker inside them; and the SELF fit that also fits the edits to it.
worst_out = worst_in = 0.0
for name in sorted(os.listdir(os.path.join(cache, "train"))):
    t, _ = st.read(os.path.join(cache, "train", name))
    for g in ("thumb", "middle_ring"):
        d = (t[f"gt_shading_without_{g}"] - t["gt_shading"])[..., 0]
        lit = t["gt_shadow"][..., 0] < 0.5
        worst_out = max(worst_out, float(np.abs(d[lit & (t["gt_shading_lit"][..., 0] == t["gt_shading"][..., 0])]).max()))
        worst_in = min(worst_in, float(d.min()))
check(worst_out == 0 and worst_in > -1.5 / 255, f"shading without a group's cast shadows: max |change| where nothing is shadowed {worst_out:.4f}, darkest change {worst_in:.4f}")
edited = os.path.join(tmp, "edited.avatar.safetensors")
out = sh(tools, "fit_avatar", cache, "--init", geo, "-o", edited, "--steps", "60", "--frames", "2",
         "--patch", "16", "--lr", "5e-3", "--shading-weight", "1", "--edit-weight", "1")
m = re.search(r"l1 ([0-9.]+) -> ([0-9.]+)", out)
check(m and float(m.group(2)) < float(m.group(1)) and "--edit-weight 1" in st.read(edited)[1]["source"],
      f"fit with --shading-weight 1 --edit-weight 1: L1 {m.group(1)} -> {m.group(2)}, recorded in the source" if m else "fit printed no loss")
exr = os.path.join(tmp, "render.exr")
r = subprocess.run([hvr, "render", "--avatar", final, "--size", "32", "--sampling", "fast", "--out", exr], capture_output=True, text=True)
shaded = re.search(r"(\d+) shaded$", r.stdout + r.stderr, re.M)  # the stats line ends with the shaded samples
stats = sh("iinfo", "-v", "--stats", exr)
names = [c.split(" (")[0] for c in re.search(r"channel list: (.*)", stats).group(1).split(", ")]
nans = next(ln.split(":")[1].split() for ln in stats.splitlines() if "NanCount" in ln)
infs = next(ln.split(":")[1].split() for ln in stats.splitlines() if "InfCount" in ln)
# No NaN anywhere; infinity only in Z, where it marks the background (OpenEXR's convention).
finite = len(names) == len(nans) == len(infs) and all(v == "0" for v in nans) and all(v == "0" for n, v in zip(names, infs) if n != "Z")
check(r.returncode == 0 and shaded and int(shaded.group(1)) > 0 and finite,
      f"the exported avatar renders: rc {r.returncode}, {shaded.group(1) if shaded else '?'} shaded samples, no NaN in any layer, Inf only in Z")
# 4. The one documented command on the same folder (tiny settings), stages and resume markers included.
outdir = os.path.join(tmp, "fit")
cmd = [tools, "fit", root, "--base", base, "-o", outdir, "--pairof-steps", "20",
       "--pairof-pool", "16", "--steps", "10", "--frames", "1", "--patch", "16", "--size", "32",
       "--calibrate-poses", "2", "--calibrate-probes", "300"]
out1 = sh(*cmd)
out2 = sh(*cmd)  # everything exists: no stage runs again
check(os.path.exists(os.path.join(outdir, "avatar.safetensors")) and "stage wall times" in out1 and "+ " not in out2,
      "tools/hvr-tools fit runs all stages once and skips finished stages on a rerun")
info = sh(hvr, "info", os.path.join(outdir, "avatar.safetensors"))
check("fast sampling: calibrated proxy shell" in info, "the trained avatar leaves fit.py calibrated for fast sampling (hvr info)")
check.exit()
