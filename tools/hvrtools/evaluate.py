#!/usr/bin/python3
"""Held-out evaluation through hvr's own renderer (reference 10.4): renders the held-out frames of an
InterHand-layout folder with `hvr batch` (the reference loader's crops, cameras and ray boxes), writes
the ground truth of the same crops (from `hvr prepare`'s cache: image x mask on black inside the ray
mask) as PNG, and runs `hvr eval` (8-bit PSNR and SSIM over the full frame).

  tools/hvr-tools evaluate ROOT --avatar A.avatar.safetensors --base BASE.hand.safetensors --cache CACHE/val -o OUTDIR
      [--split val] [--every 2]
"""
import argparse
import glob
import json
import os
import subprocess
import sys

import numpy as np
from PIL import Image

if not __package__:  # run by path: the relative imports below need the package
    raise SystemExit("run evaluate as a module of hvrtools: tools/hvr-tools evaluate ARGS")
from . import hvr_binary, st


def heldout_job(root, split, every, hands, base, avatar, size, out_dir, sampling="fast"):
    """The `hvr batch` job that renders a split of an InterHand-layout folder as `hvr prepare` cropped it
    (the reference loader's crops, cameras and ray boxes; seed 0)."""
    return {"avatar": os.path.abspath(avatar), "sampling": sampling, "size": size, "seed": 0,
            "interhand": {"annotations": os.path.abspath(os.path.join(root, "annotations", split)), "split": split,
                          "every": every, "hands": hands, "mano": os.path.abspath(base)},
            "output_dir": os.path.abspath(out_dir)}


def rendered_frames(out_dir, tool, sources, per_frame=1):
    """The manifest records of a held-out batch by frame number, checked against the cached frames'
    sources (their `file_name`: the batch renders per_frame frames of each, in order). A different
    --every or --split than hvr prepare's would otherwise pair each render with another frame's
    ground truth."""
    frames = {}
    for path in glob.glob(os.path.join(out_dir, "manifest-*.jsonl")):
        with open(path) as f:
            for line in f:
                r = json.loads(line)
                frames[r["frame"]] = r
    n = len(sources)
    for i in range(max(len(frames), n * per_frame)):
        src = frames[i]["source"] if i in frames else None
        want = sources[i // per_frame] if i // per_frame < n else None
        if src != want:
            sys.exit(f"{tool}: the batch rendered {len(frames)} frames for the {n} cached ones "
                     f"({per_frame} each); frame {i} is {src or 'missing'} but the cache's is {want or 'absent'} - "
                     "give the --split and --every that hvr prepare was given")
    return frames


def heldout_arguments(doc):
    """The command line of the tools that render a prepared held-out split (evaluate, edits)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root")
    ap.add_argument("--avatar", required=True)
    ap.add_argument("--base", required=True)
    ap.add_argument("--cache", required=True, help="hvr prepare output of the split (frame_*.safetensors)")
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--every", type=int, default=1, help="the --every given to hvr prepare")
    return ap


def main():
    ap = heldout_arguments(__doc__)
    ap.add_argument("--sampling", default="fast")
    ap.add_argument("--hands", choices=["right", "left"], default="right", help="the --hands given to hvr prepare")
    args = ap.parse_args()
    hvr = hvr_binary()
    gt_dir, pred_dir = os.path.join(args.out, "gt"), os.path.join(args.out, "render")
    os.makedirs(gt_dir, exist_ok=True)
    frames = sorted(glob.glob(os.path.join(args.cache, "frame_*.safetensors")))
    if not frames:
        sys.exit(f"evaluate.py: no frames in {args.cache}")
    sources = []
    for i, p in enumerate(frames):
        t, meta = st.read(p)
        sources.append(meta.get("file_name"))
        m = (t["mask"] * t["ray_mask"])[..., None]
        gt = t["rgb"] * m
        if meta.get("mirrored") == "1":  # a hand of the other side, cached as its mirror image: back to the real crop
            gt = gt[:, ::-1]
        Image.fromarray(np.round(np.clip(gt, 0, 1) * 255).astype(np.uint8)).save(os.path.join(gt_dir, f"frame_{i:06d}.png"))
    job = heldout_job(args.root, args.split, args.every, args.hands, args.base, args.avatar, int(t["mask"].shape[0]), pred_dir,
                      sampling=args.sampling)
    with open(os.path.join(args.out, "job.json"), "w") as f:
        json.dump(job, f, indent=1)
    subprocess.run([hvr, "batch", os.path.join(args.out, "job.json"), "--quiet"], check=True)
    rendered_frames(pred_dir, "evaluate", sources)
    r = subprocess.run([hvr, "eval", "--pred", pred_dir, "--gt", gt_dir], check=True, capture_output=True, text=True)
    print(r.stdout.strip().splitlines()[-1])
    with open(os.path.join(args.out, "eval.txt"), "w") as f:
        f.write(r.stdout)


if __name__ == "__main__":
    main()
