#!/usr/bin/python3
"""PairOF pre-training on posed meshes (reference section 9.2, a reconstruction of the COAP recipe):
for poses from the pose prior, pose the MANO-HD mesh (no learned deformation), encode the parts, sample
points per bone (half uniform in its padded box, half near its surface with 0.01 dm noise), label them
inside/outside the sealed posed mesh (generalised winding number), and fit the fused occupancy by MSE
over points inside at least one bone box. All three PairOF networks train (Adam 5e-4 x exp decay).

  pairof_pretrain.py HD.hand.safetensors OUT_pairof.ckpt [--steps 200] [--points 64]

Reports occupancy IoU (level 0.5) on held-out poses and writes {'state_dict': part_encoder.*,
local_encoder.*, decoder.*} - the layout `hvr import official --pairof` reads.
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from tools.handavatar import st  # noqa: E402
from tools.handavatar.build import anchors, partition  # noqa: E402
from tools.handavatar.model import HandAvatar  # noqa: E402
from tools.train.pose_prior import sample  # noqa: E402


def winding(points, V, F, chunk=128):
    """Generalised winding number of a closed mesh at points (N,3): ~1 inside, ~0 outside."""
    tri = V[F]  # F,3,3
    out = []
    for s in range(0, points.shape[0], chunk):
        p = points[s:s + chunk]
        a, b, c = (tri[None, :, i] - p[:, None] for i in range(3))
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        det = (a * torch.cross(b, c, dim=-1)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out.append(torch.atan2(det, den).sum(1) / (2 * np.pi))
    return torch.cat(out)


def points_for(fr, posed, per_bone, rng):
    pts = []
    for k in range(16):
        R, J, c, s = fr["R"][k], fr["J"][k], fr["box_c"][k], fr["box_s"][k]
        q = c + (torch.rand(per_bone, 3) - 0.5) * (s - 1e-3)
        pts.append(q @ R.T + J)
        surf = fr["part_samples"][k][:, :3]
        idx = torch.randint(0, surf.shape[0], (per_bone,))
        near = surf[idx] + 0.01 * torch.randn(per_bone, 3)
        pts.append(near @ R.T + J)
    return torch.cat(pts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("hd")
    ap.add_argument("out")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--points", type=int, default=64, help="points per bone and kind per step")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t, _ = st.read(args.hd)
    V = t["v_template"].shape[0]
    hd = {"v_template": t["v_template"].astype(np.float32), "faces": t["faces"].astype(np.int32), "weights": t["weights"].astype(np.float32),
          "J_regressor": t["J_regressor"].astype(np.float32), "posedirs": np.zeros((135, 3 * V), np.float32),
          "seal_loop": [int(i) for i in t["seal_loop"]] if "seal_loop" in t else []}
    model = HandAvatar(hd, partition(hd), anchors(hd, 4096, rng))
    with torch.no_grad():
        model.deformer.lin4.weight.zero_()
        model.deformer.lin4.bias.zero_()
    coap = model.smpl_body.coap
    params = list(coap.part_encoder.parameters()) + list(coap.local_encoder.parameters()) + list(coap.decoder.parameters())
    opt = torch.optim.Adam(params, lr=5e-4)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, 0.1 ** (1.0 / max(args.steps, 1)))
    faces = torch.tensor(hd["faces"]).long()
    if hd["seal_loop"]:
        loop = hd["seal_loop"]
        faces = torch.cat([faces, torch.tensor([[loop[i - 1], loop[i], V] for i in range(len(loop))])])
    gen = torch.Generator().manual_seed(args.seed)

    def batch(pose):
        fr = model.frame(torch.tensor(pose) + 0.01, torch.zeros(3), generator=gen)
        x = points_for(fr, fr["posed"], args.points, rng)
        with torch.no_grad():
            gt = (winding(x, fr["posed"], faces) > 0.5).float()
        return fr, x, gt

    def iou(n=4):
        inter = union = 0.0
        for pose in sample(np.random.default_rng(999), n):
            fr, x, gt = batch(pose)
            with torch.no_grad():
                occ, _, _, inside = model.pairof_grad(fr, x)
            m = inside.any(1)
            pred = (occ > 0.5) & m
            g = (gt > 0.5) & m
            inter += float((pred & g).sum())
            union += float((pred | g).sum())
        return inter / max(union, 1.0)

    iou0 = iou()
    print(f"held-out occupancy IoU before: {iou0:.3f}")
    t0 = time.time()
    first = last = None
    for step in range(args.steps):
        fr, x, gt = batch(sample(rng, 1)[0])
        z = coap.part_encoder(fr["part_samples"])
        occ, _, _, inside = model.pairof_grad(fr, x, z)
        m = inside.any(1)
        loss = ((occ[m] - gt[m]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        first = float(loss) if first is None else first
        last = float(loss)
        if step % max(1, args.steps // 10) == 0 or step == args.steps - 1:
            print(f"  step {step:5d}  mse {float(loss):.4f}  inside {float(gt[m].mean()):.2f}  ({time.time() - t0:.1f} s)", flush=True)
    iou1 = iou()
    print(f"held-out occupancy IoU after {args.steps} steps: {iou1:.3f} (before {iou0:.3f}); mse {first:.4f} -> {last:.4f}; {time.time() - t0:.1f} s")
    sd = {f"{name}.{k}": v for name, mod in (("part_encoder", coap.part_encoder), ("local_encoder", coap.local_encoder), ("decoder", coap.decoder))
          for k, v in mod.state_dict().items()}
    torch.save({"state_dict": sd, "global_step": args.steps}, args.out)
    print(f"wrote {args.out}")
    return iou0, iou1, first, last


if __name__ == "__main__":
    main()
