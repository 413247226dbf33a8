#!/usr/bin/python3
"""PairOF pre-training on posed meshes (reference section 9.2, a reconstruction of the COAP recipe).

For each training pose: pose the MANO-HD mesh (no learned deformation), sample points per bone (half
uniform in its padded box, half on its tight faces plus 1 mm Gaussian noise), label them inside/outside
the sealed posed mesh by the generalised winding number, once (the labelled pool is cached in memory;
labelling dominates the cost, so it is not redone per step). Each step takes one pose, fresh random part
samples for Q_part and a random subset of its points, and minimises the MSE between the fused occupancy
and the label over points inside at least one bone box. All three PairOF networks train (Adam, lr 2e-3
with exponential decay to 0.1x, or to --lr-end; the paper's 5e-4 is for 270K GPU steps). --init continues from
another avatar's PairOF (a longer budget in two runs: docs/training.md). Reports occupancy IoU (level 0.5) on
held-out poses.

  tools/hvr-tools pairof_pretrain HD.hand.safetensors OUT.avatar.safetensors [--steps 4000] [--poses ROOT/annotations/train]
      [--val-poses ROOT/annotations/val] [--init IN.avatar.safetensors] [--ckpt OUT_pairof.ckpt]

Writes an avatar (random SELF, zero M_shape offsets, trained PairOF) in the reference layout, and with
--ckpt a `pairof.ckpt` ({'state_dict': part_encoder.*, local_encoder.*, decoder.*}) that `hvr import
official --pairof` reads.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

if not __package__:  # run by path: the relative imports below need the package
    raise SystemExit("run pairof_pretrain as a module of hvrtools: tools/hvr-tools pairof_pretrain ARGS")
from . import st
from .build import anchors, partition
from .model import HandAvatar
from . import hvr_binary, loop
from .pose_prior import sample


def winding(points, tri, chunk=96):
    """Generalised winding number of a closed mesh (tri: F,3,3) at points (N,3): ~1 inside, ~0 outside."""
    out = []
    for s in range(0, points.shape[0], chunk):
        p = points[s:s + chunk]
        a, b, c = (tri[None, :, i] - p[:, None] for i in range(3))
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        det = (a * torch.cross(b, c, dim=-1)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out.append(torch.atan2(det, den).sum(1) / (2 * math.pi))
    return torch.cat(out)


def load_hd(path):
    t, meta = st.read(path)
    V = t["v_template"].shape[0]
    hd = {"v_template": t["v_template"].astype(np.float32), "faces": t["faces"].astype(np.int32), "weights": t["weights"].astype(np.float32),
          "J_regressor": t["J_regressor"].astype(np.float32), "posedirs": np.zeros((135, 3 * V), np.float32),
          "seal_loop": [int(i) for i in t["seal_loop"]] if "seal_loop" in t else []}
    return hd, meta


def geometric_init(net, d_in, bias=0.6):
    """IGR geometric initialisation of an ImplicitNet (reference 9.1): hidden N(0, 2/out), last layer
    sqrt(pi)/sqrt(in), bias -bias. Inputs beyond the first 3 of layer 0 (the latent) start at zero."""
    with torch.no_grad():
        layers = [m for n, m in sorted(net.named_children()) if n.startswith("lin")]
        for i, lin in enumerate(layers):
            out_dim, in_dim = lin.weight.shape
            if i == len(layers) - 1:
                lin.weight.normal_(math.sqrt(math.pi) / math.sqrt(in_dim), 1e-4)
                lin.bias.fill_(-bias)
            else:
                lin.weight.normal_(0.0, math.sqrt(2) / math.sqrt(out_dim))
                lin.bias.zero_()


def new_model(hd, seed, coord_init=1.0):
    """A HandAvatar with the reference initialisation. coord_init scales the local encoder's fc_pos
    columns of the 3 bone-frame coordinates (the other 64 take the part latent): the coordinates are
    ~0.1 dm, so at 1 (PyTorch's default init) they barely reach the decoder at first; 20 trains a single
    pose about twice as fast (measured in docs/training.md). An initialisation choice, not an architecture change."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    model = HandAvatar(hd, partition(hd), anchors(hd, 4096, rng))
    with torch.no_grad():
        model.deformer.lin4.weight.zero_()  # offsets exactly 0 until M_shape is trained
        model.deformer.lin4.bias.zero_()
        for blk in ("block_0", "block_1", "block_3", "block_4"):  # ResnetBlock fc_1 zero-init (reference 9.1)
            for enc in (model.smpl_body.coap.part_encoder, model.smpl_body.coap.local_encoder):
                getattr(enc, blk).fc_1.weight.zero_()
        geometric_init(model.shadow_network, 85, bias=1.0)
        model.smpl_body.coap.local_encoder.fc_pos.weight[:, 64:] *= coord_init
    return model


def sealed_faces(hd):
    faces = torch.tensor(hd["faces"]).long()
    V = hd["v_template"].shape[0]
    loop = hd["seal_loop"]
    if loop:
        faces = torch.cat([faces, torch.tensor([[loop[i - 1], loop[i], V] for i in range(len(loop))])])
    return faces


def poses_from_annotations(folder, side="right"):
    """Hand poses (n,45) of one side's hands in InterHand2.6M_<split>_MANO_NeuralAnnot.json, taken as
    flat-relative (the default hand's hands_mean is 0). Left hands come mirrored into right ones (the y
    and z of every axis-angle negated: MANO_LEFT is MANO_RIGHT's mirror image), as hvr prepare --hands
    left trains them."""
    name = [f for f in os.listdir(folder) if f.endswith("_MANO_NeuralAnnot.json")]
    if not name:
        sys.exit(f"pairof_pretrain.py: no *_MANO_NeuralAnnot.json in {folder}")
    with open(os.path.join(folder, name[0])) as f:
        m = json.load(f)
    out = []
    for cap in sorted(m, key=str):
        for fr in sorted(m[cap], key=int):
            r = m[cap][fr].get(side)
            if r:
                p = np.asarray(r["pose"][3:], np.float32)
                if side == "left":
                    p = p.reshape(15, 3) * np.array([1, -1, -1], np.float32)
                    p = p.reshape(45)
                out.append(p)
    if not out:
        sys.exit(f"pairof_pretrain.py: no {side}-hand MANO poses in {folder}")
    return np.stack(out)


def points_for(fr, per_bone, gen):
    """Per bone: per_bone uniform in the padded box (bone frame -> posed) + per_bone near its tight surface."""
    pts = []
    for k in range(16):
        R, J, c, s = fr["R"][k], fr["J"][k], fr["box_c"][k], fr["box_s"][k]
        q = c + (torch.rand(per_bone, 3, generator=gen) - 0.5) * (s - 1e-3)
        pts.append(q @ R.T + J)
        surf = fr["part_samples"][k][:128, :3]
        idx = torch.randint(0, surf.shape[0], (per_bone,), generator=gen)
        near = surf[idx] + 0.01 * torch.randn(per_bone, 3, generator=gen)
        pts.append(near @ R.T + J)
    return torch.cat(pts)


def make_pool(model, poses, per_bone, faces, seed, inside="hvr"):
    """Labelled points per pose: list of (pose45, points, labels). inside='hvr' labels with `hvr inside`
    (Embree ray parity, fast); 'winding' with the generalised winding number in torch (slow, no binary needed)."""
    gen = torch.Generator().manual_seed(seed)
    items = []
    for pose in poses:
        fr = model.frame(torch.tensor(pose) + 0.01, torch.zeros(3), generator=gen)
        items.append((np.asarray(pose, np.float32), points_for(fr, per_bone, gen), fr["posed"]))
    if inside == "winding":
        return [(p, x, (winding(x, v[faces]) > 0.5).float()) for p, x, v in items]
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = os.path.join(tmp, "in.safetensors"), os.path.join(tmp, "out.safetensors")
        t = {"faces": faces.numpy().astype(np.int32)}
        for i, (_, x, v) in enumerate(items):
            t[f"v_{i}"], t[f"p_{i}"] = v.numpy().astype(np.float32), x.numpy().astype(np.float32)
        st.write(src, t)
        subprocess.run([hvr_binary(), "inside", src, "-o", dst], check=True, stdout=subprocess.DEVNULL)
        lab, _ = st.read(dst)
    return [(p, x, torch.tensor(lab[f"inside_{i}"].astype(np.float32))) for i, (p, x, _) in enumerate(items)]


def occupancy_iou(model, pool, seed=99):
    gen = torch.Generator().manual_seed(seed)
    inter = union = 0.0
    for pose, x, gt in pool:
        fr = model.frame(torch.tensor(pose) + 0.01, torch.zeros(3), generator=gen)
        with torch.no_grad():
            occ, _, _, inside = model.pairof_grad(fr, x)
        m = inside.any(1)
        pred, g = (occ > 0.5) & m, (gt > 0.5) & m
        inter += float((pred & g).sum())
        union += float((pred | g).sum())
    return inter / max(union, 1.0)


def train(model, pool, steps, batch, lr=5e-4, seed=0, log_every=50, ckpt=None, lr_end=None):
    coap = model.smpl_body.coap
    params = list(coap.part_encoder.parameters()) + list(coap.local_encoder.parameters()) + list(coap.decoder.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    decay = (lr_end / lr) if lr_end else 0.1  # over all the steps
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, decay ** (1.0 / max(steps, 1)))
    start = loop.resume(ckpt, model, opt, sched, "PairOF pre-training")["step"]
    gen = torch.Generator().manual_seed(seed + start)
    t0 = time.time()
    hist = []
    posed = {}  # per pool index: the posed mesh and bone frames (M_shape is not trained here, so they are fixed)
    for i in range(start, steps):
        j = int(torch.randint(len(pool), (1,), generator=gen))
        pose, x, gt = pool[j]
        sel = torch.randperm(x.shape[0], generator=gen)[:batch]
        if j not in posed:
            with torch.no_grad():
                posed[j] = model.frame(torch.tensor(pose) + 0.01, torch.zeros(3), part_samples=torch.zeros(16, 256, 6))
        fr = posed[j]
        # fresh part samples each step, drawn from the same generator stream as model.frame would draw them
        parts = model.sample_parts(fr["posed"], fr["R"], fr["J"], gen)
        z = coap.part_encoder(parts)
        occ, _, _, inside = model.pairof_grad(fr, x[sel], z)
        m = inside.any(1)
        hist.append(loop.step(opt, sched, ((occ[m] - gt[sel][m]) ** 2).mean()))
        done = i + 1
        if done % log_every == 0 or done == steps:
            print(f"  pairof step {done}/{steps}  mse {np.mean(hist[-log_every:]):.4f}  lr {sched.get_last_lr()[0]:.2e}  "
                  f"{loop.eta(t0, done, start, steps)}", flush=True)
            if ckpt:
                loop.save_checkpoint(ckpt, done, model, opt, sched)
    return hist


def load_pairof(model, path):
    """Copies the PairOF tensors (part encoder, local encoder, decoder) of an avatar file into model."""
    t, _ = st.read(path)
    own = {k: v for k, v in model.state_dict().items() if k.startswith("smpl_body.coap.")}
    missing = [k for k in own if k not in t]
    if missing:
        sys.exit(f"pairof_pretrain: {path} is not an avatar with a PairOF: no tensor '{missing[0]}' ({len(missing)} missing)")
    with torch.no_grad():
        for k, v in own.items():
            if tuple(t[k].shape) != tuple(v.shape):
                sys.exit(f"pairof_pretrain: {path}: tensor '{k}' has shape {tuple(t[k].shape)}, expected {tuple(v.shape)}")
            v.copy_(torch.tensor(t[k].astype(np.float32)))
    print(f"PairOF initialised from {path} ({len(own)} tensors)", flush=True)


def save_avatar(model, path, meta):
    sd = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}
    st.write(path + ".tmp", sd, meta)
    os.replace(path + ".tmp", path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("hd")
    ap.add_argument("out")
    ap.add_argument("--poses", help="annotation folder whose MANO poses are the training poses (default: the pose prior)")
    ap.add_argument("--val-poses", help="annotation folder of held-out poses (default: the pose prior, another seed)")
    ap.add_argument("--side", choices=["right", "left"], default="right", help="which hands of --poses / --val-poses (left: mirrored into right)")
    ap.add_argument("--prior-poses", type=int, default=64, help="training poses drawn from the pose prior when --poses is absent")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch", type=int, default=1024, help="points per step")
    ap.add_argument("--pool", type=int, default=128, help="labelled points per bone and kind per pose")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=2e-3, help="initial learning rate (the paper: 5e-4 for 270K GPU steps)")
    ap.add_argument("--lr-end", type=float, help="learning rate after the last step (default: 0.1 x --lr)")
    ap.add_argument("--init", help="start from this avatar's PairOF (part encoder, local encoder, decoder) instead of the reference initialisation")
    ap.add_argument("--coord-init", type=float, default=20.0, help="init scale of the coordinate inputs (see new_model)")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--ckpt", help="also write pairof.ckpt (reference layout) here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    hd, meta = load_hd(args.hd)
    model = new_model(hd, args.seed, args.coord_init)
    if args.init:
        load_pairof(model, args.init)
    faces = sealed_faces(hd)
    train_poses = poses_from_annotations(args.poses, args.side) if args.poses else sample(np.random.default_rng(args.seed), args.prior_poses)
    val_poses = poses_from_annotations(args.val_poses, args.side)[::3] if args.val_poses else sample(np.random.default_rng(args.seed + 999), 8)
    t0 = time.time()
    pool = make_pool(model, train_poses, args.pool, faces, args.seed)
    val = make_pool(model, val_poses, args.pool, faces, args.seed + 1)
    t_label = time.time() - t0
    iou0 = occupancy_iou(model, val)
    print(f"labelled {len(pool)} training + {len(val)} held-out poses in {t_label:.0f} s; held-out IoU before: {iou0:.3f}")
    t1 = time.time()
    hist = train(model, pool, args.steps, args.batch, lr=args.lr, seed=args.seed, ckpt=args.out + ".resume.pt", lr_end=args.lr_end)
    t_train = time.time() - t1
    iou1, iou_tr = occupancy_iou(model, val), occupancy_iou(model, pool[::8])
    print(f"PairOF: {args.steps} steps in {t_train:.0f} s ({t_train / max(args.steps, 1):.2f} s/step); mse {np.mean(hist[:20]):.4f} -> "
          f"{np.mean(hist[-50:]):.4f}; occupancy IoU (level 0.5) held-out {iou0:.3f} -> {iou1:.3f}, training poses {iou_tr:.3f}")
    init_note = f" from {os.path.basename(args.init)}" if args.init else ""
    save_avatar(model, args.out, {"format": "hvr.avatar/1", "name": os.path.basename(args.out).split(".")[0], "side": meta.get("side", "right"),
                                  "distal_ids": json.dumps([int(i) for i in np.asarray(st.read(args.hd)[0]["tip_ids"])[[1, 2, 4, 3, 0]]]),
                                  "source": f"tools/hvrtools/pairof_pretrain.py ({args.steps} steps{init_note}, held-out IoU {iou1:.3f})",
                                  "pairof_iou_heldout": f"{iou1:.4f}"})
    if args.ckpt:
        coap = model.smpl_body.coap
        sd = {f"{name}.{k}": v for name, mod in (("part_encoder", coap.part_encoder), ("local_encoder", coap.local_encoder), ("decoder", coap.decoder))
              for k, v in mod.state_dict().items()}
        torch.save({"state_dict": sd, "global_step": args.steps}, args.ckpt)
    print(f"wrote {args.out}")
    return {"iou_before": iou0, "iou_after": iou1, "iou_train": iou_tr, "mse_first": float(np.mean(hist[:20])), "mse_last": float(np.mean(hist[-50:]))}


if __name__ == "__main__":
    main()
