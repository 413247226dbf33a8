#!/usr/bin/python3
"""One subject of an InterHand2.6M download as a folder hvr's trainer reads (docs/real-data.md).

  tools/hvr-tools subset_interhand --annotations ANN --images IMG DST --split train --subject Capture0/ROM04_RT_Occlusion
      [--as train] [--camera ID] [--every N] [--hands right|left|both]

ANN holds <split>/InterHand2.6M_<split>_{data,camera,joint_3d,MANO_NeuralAnnot}.json, IMG holds
<split>/<file_name> (InterHand2.6M's images/ folder). A split's annotations cover every capture and
sequence; an avatar is one person, so this keeps the images whose file_name contains SUBJECT + "/"
(all cameras of that sequence, as the reference's subject string does; --camera keeps one), every N-th
of them, and only the capture's cameras, joints and MANO fits. DST gets annotations/<as>/ (the four
files, filtered) and images/<as> -> IMG/<split> (a symbolic link: nothing is copied). Run it once for
the training sequence and once (--as val) for a held-out one.
"""
import argparse
import json
import os
import sys


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dst")
    ap.add_argument("--annotations", required=True, help="folder with <split>/InterHand2.6M_<split>_*.json")
    ap.add_argument("--images", required=True, help="folder with <split>/<file_name>")
    ap.add_argument("--split", required=True, help="the download's split: train, val or test")
    ap.add_argument("--subject", required=True, help="Capture<c>/<sequence>, e.g. Capture0/ROM04_RT_Occlusion")
    ap.add_argument("--as", dest="as_", default="", help="split name in DST (default: --split)")
    ap.add_argument("--camera", default="", help="keep only this camera id")
    ap.add_argument("--every", type=int, default=1, help="keep every n-th matching image")
    ap.add_argument("--hands", choices=["right", "left", "both"], default="both", help="annotations' hand_type to keep")
    a = ap.parse_args()
    if a.every < 1:
        sys.exit("subset_interhand.py: --every must be >= 1")
    out_split = a.as_ or a.split
    src = os.path.join(a.annotations, a.split)
    docs = {}
    for n in ("data", "camera", "joint_3d", "MANO_NeuralAnnot"):
        path = os.path.join(src, f"InterHand2.6M_{a.split}_{n}.json")
        if not os.path.exists(path):
            sys.exit(f"subset_interhand.py: {path} is missing (expected the four InterHand2.6M annotation files of split {a.split})")
        with open(path) as f:
            docs[n] = json.load(f)
    key = a.subject.strip("/") + "/"
    hands = {"right", "left"} if a.hands == "both" else {a.hands}
    by_image = {}
    for an in docs["data"]["annotations"]:
        if an.get("hand_type") in hands:
            by_image.setdefault(an["image_id"], []).append(an)
    images = [im for im in docs["data"]["images"]
              if key in im["file_name"] and (not a.camera or str(im["camera"]) == a.camera) and im["id"] in by_image]
    images = images[::a.every]
    if not images:
        which = "hand" if a.hands == "both" else f"{a.hands}-hand"
        sys.exit(f"subset_interhand.py: no {which} image of split {a.split} has '{key}' in its file_name"
                 + (f" and camera {a.camera}" if a.camera else ""))
    ids = {im["id"] for im in images}
    caps = {str(im["capture"]) for im in images}
    frames = {(str(im["capture"]), str(im["frame_idx"])) for im in images}
    out = {
        "data": {"images": images, "annotations": [an for an in docs["data"]["annotations"] if an["image_id"] in ids and an.get("hand_type") in hands]},
        "camera": {c: docs["camera"][c] for c in caps if c in docs["camera"]},
        "joint_3d": {c: {f: v for f, v in docs["joint_3d"].get(c, {}).items() if (c, f) in frames} for c in caps},
        "MANO_NeuralAnnot": {c: {f: v for f, v in docs["MANO_NeuralAnnot"].get(c, {}).items() if (c, f) in frames} for c in caps},
    }
    for k in ("data",):
        for extra in docs[k]:
            if extra not in out[k]:
                out[k][extra] = docs[k][extra]  # (COCO's info, licences, categories...)
    dst = os.path.join(a.dst, "annotations", out_split)
    os.makedirs(dst, exist_ok=True)
    for n, d in out.items():
        path = os.path.join(dst, f"InterHand2.6M_{out_split}_{n}.json")
        with open(path + ".tmp", "w") as f:
            json.dump(d, f)
        os.replace(path + ".tmp", path)
    link = os.path.join(a.dst, "images", out_split)
    os.makedirs(os.path.dirname(link), exist_ok=True)
    target = os.path.abspath(os.path.join(a.images, a.split))
    if os.path.islink(link) and os.readlink(link) != target:
        os.remove(link)
    if not os.path.lexists(link):
        os.symlink(target, link)
    print(f"subset_interhand.py: {len(images)} images ({len(out['data']['annotations'])} hand annotations) of {key} "
          f"from split {a.split} -> {a.dst} (split {out_split}; images/{out_split} -> {target})")


if __name__ == "__main__":
    main()
