#!/usr/bin/python3
"""Synthetic monocular video of a hand model, step 1 of 2: the pose sequence and the camera path,
written as InterHand2.6M annotations (handavatar-reference.md section 10.1). Step 2, `hvr synth`, renders
the images, masks, albedo and shading ground truth for every annotated frame.

  tools/hvr-tools make_synthetic HAND.hand.safetensors ROOT [--train 96] [--val 24] [--size 512] [--seed 3]

Poses: key frames every 8 frames drawn from the pose prior (tools/hvrtools/pose_prior.py: finger-level
composition of the key poses, blended), linearly interpolated between key frames. The held-out split
('val') uses its own key frames (a different seed), so its poses are not in the training set.
Camera: one camera per frame (InterHand ids cam0000..), on a slow orbit about the hand's vertical axis
(fingers up) between the palm side and the back, 0.6 m away, 512x512, focal 1000 px.
Layout under ROOT:
  annotations/<split>/InterHand2.6M_<split>_{data,camera,joint_3d,MANO_NeuralAnnot}.json
  images/<split>/Capture0/synth_<split>/cam<id>/image<frame>.png   (by hvr synth; also masks_removeblack/,
  albedo/, shading/ and palm/ (pixels of bone 0) with the same relative paths)
Units and conventions are InterHand's: millimetres, camrot world->camera, campos the camera centre,
MANO pose = world root axis-angle + 45 hand components relative to hands_mean, trans in metres.
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

if not __package__:  # run by path: the relative imports below need the package
    raise SystemExit("run make_synthetic as a module of hvrtools: tools/hvr-tools make_synthetic ARGS")
from . import st
from .kinematics import blend, rodrigues, skinning_transforms, world_transforms
from .pose_prior import sample


def forward(h, pose48):
    """Linear blend skinning of the hand model (no shape, no pose blend shapes), float64: vertices, joints (m)."""
    v0, W = (torch.tensor(h[k], dtype=torch.float64) for k in ("v_template", "weights"))
    J = torch.tensor(h["J_regressor"], dtype=torch.float64) @ v0
    G = world_transforms(rodrigues(torch.tensor(pose48, dtype=torch.float64).view(16, 3)), J, h["parents"])
    return blend(W, skinning_transforms(G, J), v0).numpy(), G[:, :3, 3].numpy()


def pose_sequence(rng, n, every=8):
    keys = sample(rng, n // every + 2)
    out = np.zeros((n, 45), np.float32)
    for i in range(n):
        k, a = divmod(i, every)
        a = a / every
        out[i] = (1 - a) * keys[k] + a * keys[k + 1]
    return out


def look_at(eye, target, down):
    z = target - eye
    z /= np.linalg.norm(z)
    y = down - z * (down @ z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("hand", help="base hand model (*.hand.safetensors), e.g. assets/hands/webxr_right.hand.safetensors")
    ap.add_argument("root")
    ap.add_argument("--train", type=int, default=96)
    ap.add_argument("--val", type=int, default=24)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--focal", type=float, default=1000.0)
    ap.add_argument("--distance", type=float, default=0.6, help="camera distance (m)")
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    h, meta = st.read(args.hand)
    if meta.get("side", "right") != "right":
        sys.exit("make_synthetic.py: only right hands are written (InterHand 'right' entries)")
    hands_mean = h["hands_mean"].astype(np.float64)
    tips = [int(t) for t in h["tip_ids"]]  # thumb, index, middle, ring, pinky
    # InterHand joint order: thumb4..1, index4..1, middle4..1, ring4..1, pinky4..1, wrist (tip first).
    chains = {"thumb": [13, 14, 15], "index": [1, 2, 3], "middle": [4, 5, 6], "ring": [10, 11, 12], "pinky": [7, 8, 9]}
    for split, n, seed in (("train", args.train, args.seed), ("val", args.val, args.seed + 1000)):
        if n <= 0:
            continue
        rng = np.random.default_rng(seed)
        poses = pose_sequence(rng, n)
        # Hand orientation: fingers up in the image (world -y is up for the cameras below: 'down' = +y).
        data = {"images": [], "annotations": []}
        cams = {"0": {"campos": {}, "camrot": {}, "focal": {}, "princpt": {}}}
        j3d, mano = {"0": {}}, {"0": {}}
        v_rest, j_rest = forward(h, np.zeros(48))
        centre = j_rest[4]
        for i in range(n):
            u = i / max(n - 1, 1)
            root = np.array([0.15 * np.sin(2 * np.pi * 1.3 * u + seed), 0.0, 0.12 * np.sin(2 * np.pi * 0.9 * u)])
            pose48 = np.concatenate([root, poses[i].astype(np.float64)])
            v, j = forward(h, pose48)
            trans = -centre  # world: the rest middle-finger MCP at the origin
            v, j = v + trans, j + trans
            # Slow orbit: from the palm side (-x) over the thumb side to the back (+x) and back.
            phi = np.deg2rad(-150 + 120 * (1 - np.cos(np.pi * 1.5 * u)))
            eye = args.distance * np.array([np.cos(phi), -0.15, np.sin(phi)])
            R = look_at(eye, np.zeros(3), np.array([0.0, 1.0, 0.0]))
            cam = f"{i:04d}"
            file = f"Capture0/synth_{split}/cam{cam}/image{i:05d}.png"
            pc = (v - eye) @ R.T
            px = args.focal * pc[:, 0] / pc[:, 2] + args.size / 2
            py = args.focal * pc[:, 1] / pc[:, 2] + args.size / 2
            bbox = [float(px.min()), float(py.min()), float(px.max() - px.min()), float(py.max() - py.min())]
            data["images"].append({"id": i, "file_name": file, "width": args.size, "height": args.size, "capture": 0,
                                   "camera": cam, "frame_idx": i, "seq_name": f"synth_{split}"})
            data["annotations"].append({"id": i, "image_id": i, "bbox": bbox, "hand_type": "right", "joint_valid": [[1]] * 21 + [[0]] * 21})
            cams["0"]["campos"][cam] = (1000 * eye).tolist()
            cams["0"]["camrot"][cam] = R.tolist()
            cams["0"]["focal"][cam] = [args.focal, args.focal]
            cams["0"]["princpt"][cam] = [args.size / 2, args.size / 2]
            tip_pos = v[tips]
            rows = []
            for f_i, name in enumerate(["thumb", "index", "middle", "ring", "pinky"]):
                rows += [tip_pos[f_i]] + [j[k] for k in reversed(chains[name])]
            rows.append(j[0])
            world = np.concatenate([np.array(rows), np.zeros((21, 3))]) * 1000
            j3d["0"][str(i)] = {"world_coord": world.tolist(), "joint_valid": [1] * 21 + [0] * 21, "hand_type": "right"}
            mano["0"][str(i)] = {"right": {"pose": np.concatenate([root, poses[i] - hands_mean]).tolist(), "shape": [0.0] * 10,
                                           "trans": trans.tolist()}, "left": None}
        ann = os.path.join(args.root, "annotations", split)
        os.makedirs(ann, exist_ok=True)
        for name, obj in (("data", data), ("camera", cams), ("joint_3d", j3d), ("MANO_NeuralAnnot", mano)):
            path = os.path.join(ann, f"InterHand2.6M_{split}_{name}.json")
            with open(path + ".tmp", "w") as f:
                json.dump(obj, f)
            os.replace(path + ".tmp", path)
        print(f"{split}: {n} frames -> {ann}")


if __name__ == "__main__":
    main()
