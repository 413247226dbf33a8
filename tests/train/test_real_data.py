#!/usr/bin/python3
"""docs/real-data.md step by step, on stand-ins built here (nothing from MANO or InterHand2.6M): a
MANO-shaped pickle written from hvr's open default hand (the pickle layout of MANO_RIGHT.pkl, chumpy
stand-in classes included) and an InterHand2.6M-layout capture of it - make_synthetic.py's annotations,
hvr synth's images standing in for the photographs, no masks (a real capture has none) - with a
left-hand annotation added to the held-out split (frame 0 mirrored: image, camera, wrist, pose, bbox).
  1. hvr import mano: the hand model holds the pickle's template exactly;
  2. hvr masks: masks_removeblack/ for every annotation; IoU >= 0.95 with the synthetic ground-truth
     masks (the default hand at MANO resolution against its MANO-HD render);
  3. tools/hvr-tools fit with a tiny budget: a calibrated avatar;
  4. tools/hvr-tools evaluate: held-out PSNR through hvr batch + hvr eval, above the untrained geometry's;
  5. hvr batch, both hands in one job: one frame per annotation, the left one rendered as a left hand,
     each frame's alpha covering its mask crop (IoU >= 0.5 at this budget).
Usage: test_real_data.py SRC BIN"""
import glob
import json
import os
import re
import subprocess
import sys
import tempfile

import numpy as np
from PIL import Image

src, bin_dir = sys.argv[1:3]
sys.path.insert(0, os.path.join(src, "tests", "service"))
from common import Checks, must  # noqa: E402
from hvrtools import st  # noqa: E402

hvr = os.path.join(bin_dir, "client", "hvr")
os.environ["HVR_BIN"] = hvr
py = "/usr/bin/python3"
tools = os.path.join(src, "tools", "hvr-tools")
tmp = tempfile.mkdtemp(prefix="hvr_real_data_")
check = Checks()
sh = must


def iou(a, b):
    return float((a & b).sum()) / max(1.0, float((a | b).sum()))


# The stand-in MANO_RIGHT.pkl: the default hand's arrays in MANO's pickle layout (tests/fixtures/mano_pickle.py).
sys.path.insert(0, os.path.join(src, "tests", "fixtures"))
from mano_pickle import mano_pickle  # noqa: E402

default_hand = os.path.join(src, "assets/hands/webxr_right.hand.safetensors")
h, _ = st.read(default_hand)
pkl = os.path.join(tmp, "MANO_RIGHT.pkl")
open(pkl, "wb").write(mano_pickle(h["v_template"], h["faces"], h["weights"], np.asarray(h["parents"]), h["J_regressor"], h["shapedirs"], h["posedirs"],
                                  h["hands_components"], h["hands_mean"], np.zeros((16, 45))))

# 1. Import.
mano_hand = os.path.join(tmp, "mano_right.hand.safetensors")
tips = ",".join(str(int(i)) for i in np.asarray(h["tip_ids"]))
sh(hvr, "import", "mano", pkl, "-o", mano_hand, "--tips", tips)
m, _ = st.read(mano_hand)
check(np.array_equal(m["v_template"], h["v_template"]) and np.array_equal(m["faces"], h["faces"]),
      "hvr import mano: the template and faces of the pickle, exactly")

# The "download": annotations, images (hvr synth), a left annotation; its masks are the truth that
# hvr masks is judged by (a real download has none).
root = os.path.join(tmp, "download")
sh(tools, "make_synthetic", mano_hand, root, "--train", "6", "--val", "2", "--size", "192", "--focal", "360")
hd = os.path.join(tmp, "hd.hand.safetensors")
sh(hvr, "hd", mano_hand, "-o", hd)
sh(hvr, "synth", root, "--hand", hd, "--base", mano_hand, "--supersample", "1")
ann = os.path.join(root, "annotations", "val")
docs = {n: json.load(open(os.path.join(ann, f"InterHand2.6M_val_{n}.json"))) for n in ("data", "camera", "joint_3d", "MANO_NeuralAnnot")}
im0 = docs["data"]["images"][0]
an0 = next(a for a in docs["data"]["annotations"] if a["image_id"] == im0["id"])
cap, fidx, cam0 = str(im0["capture"]), str(im0["frame_idx"]), im0["camera"]
S = np.diag([-1.0, 1.0, 1.0])
left_cam, left_fidx = "9999", str(int(fidx) + 100000)
left_file = im0["file_name"].replace(f"cam{cam0}", f"cam{left_cam}")
docs["data"]["images"].append(dict(im0, id=max(i["id"] for i in docs["data"]["images"]) + 1, file_name=left_file, camera=left_cam, frame_idx=int(left_fidx)))
x, y, w, hh = an0["bbox"]
docs["data"]["annotations"].append(dict(an0, image_id=docs["data"]["images"][-1]["id"], bbox=[im0["width"] - x - w, y, w, hh], hand_type="left"))
c = docs["camera"][cap]
c["camrot"][left_cam] = (S @ np.array(c["camrot"][cam0]) @ S).tolist()
c["campos"][left_cam] = (S @ np.array(c["campos"][cam0])).tolist()
c["focal"][left_cam] = c["focal"][cam0]
c["princpt"][left_cam] = [im0["width"] - 1 - c["princpt"][cam0][0], c["princpt"][cam0][1]]
wc = docs["joint_3d"][cap][fidx]["world_coord"]
docs["joint_3d"][cap][left_fidx] = {"world_coord": [[0, 0, 0]] * 41 + [(S @ np.array(wc[20])).tolist()]}
r0 = docs["MANO_NeuralAnnot"][cap][fidx]["right"]
docs["MANO_NeuralAnnot"][cap][left_fidx] = {"right": None, "left": dict(r0, pose=[v if k % 3 == 0 else -v for k, v in enumerate(r0["pose"])])}
for n, d in docs.items():
    json.dump(d, open(os.path.join(ann, f"InterHand2.6M_val_{n}.json"), "w"))
for sub in ("images", "masks_removeblack"):
    src_img = os.path.join(root, sub, "val", im0["file_name"])
    dst = os.path.join(root, sub, "val", left_file)
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    Image.open(src_img).transpose(Image.FLIP_LEFT_RIGHT).save(dst)
truth = os.path.join(root, "masks_removeblack")

# One subject of the download as the capture folder the trainer reads (annotations filtered, images linked).
download = root
root = os.path.join(tmp, "capture")
for split, subject in (("train", "Capture0/synth_train"), ("val", "Capture0/synth_val")):
    sh(tools, "subset_interhand", root, "--annotations", os.path.join(download, "annotations"), "--images", os.path.join(download, "images"), "--split", split,
       "--subject", subject)
r = subprocess.run([tools, "subset_interhand", os.path.join(tmp, "none"), "--annotations", os.path.join(download, "annotations"), "--images",
                    os.path.join(download, "images"), "--split", "train", "--subject", "Capture0/ROM99"], capture_output=True, text=True)
n_train = len(json.load(open(os.path.join(root, "annotations", "train", "InterHand2.6M_train_data.json")))["images"])
check(n_train == 6 and r.returncode != 0 and "no hand image of split train has 'Capture0/ROM99/'" in r.stderr,
      f"subset_interhand.py: the subject's 6 training images; an unknown subject is an error ({r.stderr.strip()})")
ann = os.path.join(root, "annotations", "val")

# 2. Masks.
out = sh(hvr, "masks", root, "--base", mano_hand, "--hands", "both")
masks = sorted(glob.glob(os.path.join(truth, "*", "*", "*", "*", "*.png")))
ious = []
for t in masks:
    mine = t.replace(truth, os.path.join(root, "masks_removeblack"))  # (the capture's own masks)
    ious.append(iou(np.array(Image.open(t))[..., 0] > 127, np.array(Image.open(mine))[..., 0] > 127) if os.path.exists(mine) else 0.0)
check(len(masks) == 9 and min(ious) >= 0.95, f"hvr masks: {len(masks)} masks (6 + 2 right, 1 left), IoU with the true masks {min(ious):.3f} .. {max(ious):.3f} (>= 0.95)")

# 3. Fit (tiny budget), 4. evaluate.
fit = os.path.join(tmp, "fit")
sh(tools, "fit", root, "--base", mano_hand, "-o", fit, "--pairof-steps", "150", "--pairof-pool", "32",
   "--steps", "60", "--frames", "2", "--patch", "16", "--size", "64", "--calibrate-poses", "2", "--calibrate-probes", "300")
avatar = os.path.join(fit, "avatar.safetensors")
check("calibrated proxy shell" in sh(hvr, "info", avatar), "tools/hvr-tools fit: a trained avatar, calibrated for fast sampling")


def held_out_psnr(av, name):
    r = sh(tools, "evaluate", root, "--avatar", av, "--base", mano_hand, "--cache", os.path.join(fit, "cache", "val"),
           "-o", os.path.join(tmp, name))
    m = re.search(r"PSNR ([0-9.]+)", r)
    return float(m.group(1)) if m else 0.0, r.strip().splitlines()[-1]


p_geo, line_geo = held_out_psnr(os.path.join(fit, "geometry.avatar.safetensors"), "eval_geometry")
p_fit, line_fit = held_out_psnr(avatar, "eval_fit")
check(p_fit > p_geo + 1.0, f"evaluate.py (hvr batch + hvr eval) on the held-out split: trained {p_fit:.2f} dB against the untrained SELF's {p_geo:.2f} dB ({line_fit})")
# A split or --every other than prepare's would pair each render with another frame's ground truth: refused.
r = subprocess.run([tools, "evaluate", root, "--avatar", avatar, "--base", mano_hand, "--cache", os.path.join(fit, "cache", "val"),
                    "-o", os.path.join(tmp, "eval_wrong"), "--split", "train"], capture_output=True, text=True)
check(r.returncode != 0 and "give the --split and --every that hvr prepare was given" in r.stderr,
      f"evaluate.py with another split than the cache's: refused ({(r.stderr.strip().splitlines() or ['?'])[-1][:160]})")

# 5. Both hands in one batch job (the held-out split: 2 right frames, 1 left).
job = {"avatar": avatar, "sampling": "fast", "size": 64, "encoding": "png", "layers": ["rgba"],
       "interhand": {"annotations": ann, "split": "val", "hands": "both", "mano": mano_hand}, "output_dir": os.path.join(tmp, "both")}
json.dump(job, open(os.path.join(tmp, "both.json"), "w"))
sh(hvr, "batch", os.path.join(tmp, "both.json"), "--quiet")
lines = [json.loads(ln) for f in glob.glob(os.path.join(tmp, "both", "manifest-*.jsonl")) for ln in open(f)]
sides = sorted(ln["side"] for ln in lines)
check(sides == ["left", "right", "right"], f"hvr batch: one frame per annotation of both hands ({sides})")
cache_both = os.path.join(tmp, "cache_both")
sh(hvr, "prepare", root, "--avatar", avatar, "--base", mano_hand, "-o", cache_both, "--splits", "val", "--size", "64", "--hands", "both")
worst = 1.0
for ln in lines:
    alpha = np.array(Image.open(os.path.join(tmp, "both", ln["file"])))[..., 3] > 127  # (PNG: the rgba layer, alpha in A)
    t, meta = st.read(os.path.join(cache_both, "val", f"frame_{ln['frame']:05d}.safetensors"))
    mask = t["mask"] > 0.5
    if meta.get("mirrored") == "1":  # the left hand, cached as its mirror image
        mask = mask[:, ::-1]
    worst = min(worst, iou(alpha, mask))
check(worst >= 0.5, f"each frame's alpha covers its mask crop: IoU >= {worst:.3f} (>= 0.5)")
check.exit()
