#!/usr/bin/python3
"""Create an avatar from a monocular video in InterHand2.6M layout, in one command (docs/training.md).

  tools/hvr-tools fit ROOT --base BASE.hand.safetensors -o OUTDIR [--pairof-steps 10000] [--steps 2000] [--every 2]

ROOT holds annotations/<split>/InterHand2.6M_<split>_{data,camera,joint_3d,MANO_NeuralAnnot}.json,
images/<split>/<file_name> and masks_removeblack/<split>/<file_name> (optionally albedo/ and shading/
ground truth, as tools/hvrtools/make_synthetic.py + hvr synth write). BASE is the hand model the MANO
parameters refer to (your MANO imported with `hvr import mano`, or hvr's default hand).
Stages (each skipped when its output exists, and the two training stages resume from checkpoints):
  1. OUTDIR/hd.hand.safetensors        hvr hd BASE (MANO-HD: subdivision, smoothing, wrist loop)
  2. OUTDIR/geometry.avatar.safetensors PairOF pre-trained on the training poses' posed meshes
  3. OUTDIR/cache/                      hvr prepare: 256x256 crops + shaded samples of that geometry
  4. OUTDIR/avatar.safetensors          SELF (albedo x illumination) fitted to the training frames
  5. (same file)                        hvr calibrate: the fast-sampling shell margins (OUTDIR/calibrated marks it)
and the held-out split is evaluated at the end (PSNR, albedo PSNR and illumination correlation when
ground truth exists). The result renders with `hvr render --avatar OUTDIR/avatar.safetensors`.
"""
import argparse
import os
import subprocess
import time

if not __package__:  # run by path: the relative imports below need the package
    raise SystemExit("run fit as a module of hvrtools: tools/hvr-tools fit ARGS")
from . import child_env, hvr_binary, module_command


def run(cmd):
    print("+ " + " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env=child_env())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root")
    ap.add_argument("--base", required=True)
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--train-split", default="train")
    ap.add_argument("--val-split", default="val")
    ap.add_argument("--pairof-steps", type=int, default=10000)
    ap.add_argument("--pairof-lr", type=float, default=2e-3)
    ap.add_argument("--pairof-lr-end", type=float, help="pairof_pretrain --lr-end (default: 0.1 x --pairof-lr)")
    ap.add_argument("--pairof-coord-init", type=float, default=20.0)
    ap.add_argument("--pairof-init", help="continue from this avatar's PairOF (pairof_pretrain --init), e.g. an earlier run's geometry")
    ap.add_argument("--pairof-pool", type=int, default=512)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--lr", type=float, default=2e-3, help="SELF learning rate (the paper: 5e-4 for 50K GPU steps)")
    ap.add_argument("--illum-bias", default="1.0", help="M_illum output-layer restart (fit_avatar.py --illum-bias)")
    ap.add_argument("--shading-weight", type=float, default=0.0,
                    help="fit_avatar.py --shading-weight: also fit the illumination to the shading ground truth (synthetic videos only)")
    ap.add_argument("--edit-weight", type=float, default=0.0,
                    help="fit_avatar.py --edit-weight: also fit the shadow edits to the shading without their bones' cast shadows (synthetic videos only)")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--patch", type=int, default=32)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--every", type=int, default=1, help="use every n-th annotated frame")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--side", choices=["right", "left"], default="right",
                    help="which hands of the video to fit; left hands are mirrored into a right-hand avatar (which renders them by mirroring)")
    ap.add_argument("--calibrate-poses", type=int, default=24, help="hvr calibrate --poses")
    ap.add_argument("--calibrate-probes", type=int, default=3000, help="hvr calibrate --probes (vertices per pose)")
    args = ap.parse_args()
    hvr = hvr_binary()
    os.makedirs(args.out, exist_ok=True)
    hd = os.path.join(args.out, "hd.hand.safetensors")
    geo = os.path.join(args.out, "geometry.avatar.safetensors")
    cache = os.path.join(args.out, "cache")
    final = os.path.join(args.out, "avatar.safetensors")
    ann = lambda s: os.path.join(args.root, "annotations", s)  # noqa: E731
    has_val = os.path.isdir(ann(args.val_split))
    times = {}
    t = time.time()
    if not os.path.exists(hd):
        run([hvr, "hd", args.base, "-o", hd])
    times["hd"] = time.time() - t
    t = time.time()
    if not os.path.exists(geo):
        cmd = module_command("pairof_pretrain") + [hd, geo, "--poses", ann(args.train_split), "--steps", str(args.pairof_steps),
               "--pool", str(args.pairof_pool), "--lr", str(args.pairof_lr), "--coord-init", str(args.pairof_coord_init), "--side", args.side]
        if has_val:
            cmd += ["--val-poses", ann(args.val_split)]
        if args.pairof_init:
            cmd += ["--init", args.pairof_init]
        if args.pairof_lr_end:
            cmd += ["--lr-end", str(args.pairof_lr_end)]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        run(cmd)
    times["pairof"] = time.time() - t
    t = time.time()
    splits = [args.train_split] + ([args.val_split] if has_val else [])
    done_marker = os.path.join(cache, ".complete")
    if not os.path.exists(done_marker):
        run([hvr, "prepare", args.root, "--avatar", geo, "--base", args.base, "-o", cache, "--splits", ",".join(splits),
             "--size", str(args.size), "--every", str(args.every), "--hands", args.side])
        if args.train_split != "train" or (has_val and args.val_split != "val"):
            for s, alias in ((args.train_split, "train"), (args.val_split, "val")):
                if os.path.isdir(os.path.join(cache, s)) and not os.path.exists(os.path.join(cache, alias)):
                    os.symlink(s, os.path.join(cache, alias))
        open(done_marker, "w").close()
    times["prepare"] = time.time() - t
    t = time.time()
    if not os.path.exists(final):
        cmd = module_command("fit_avatar") + [cache, "--init", geo, "-o", final, "--steps", str(args.steps),
               "--frames", str(args.frames), "--patch", str(args.patch), "--lr", str(args.lr),
               "--illum-bias", args.illum_bias, "--shading-weight", str(args.shading_weight),
               "--edit-weight", str(args.edit_weight), "--pictures", os.path.join(args.out, "heldout.png")]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        run(cmd)
    times["fit"] = time.time() - t
    t = time.time()
    calibrated = os.path.join(args.out, "calibrated")
    if not os.path.exists(calibrated):
        run([hvr, "calibrate", final, "--poses", str(args.calibrate_poses), "--probes", str(args.calibrate_probes)])
        open(calibrated, "w").close()
    times["calibrate"] = time.time() - t
    print("stage wall times: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()))
    print(f"avatar: {final}")


if __name__ == "__main__":
    main()
