#!/usr/bin/python3
"""Fit an avatar's appearance (SELF: color_dict, M_albedo, M_illum) to a monocular video with the
geometry fixed: the CPU recipe of hvr (docs/training.md).

Input: a cache written by `hvr prepare` (per frame: the 256x256 crop of the image and mask, and every
shaded sample of the avatar's fixed geometry with its compositing weight, directed occupancy, 4 nearest
anchors and IDW weights). Per step: `--frames` random frames, two patches each (reference 9.1: 32x32,
centre on the mask with probability 0.8, else inside the ray box off the mask, clamped to the image),
a random background colour per frame; loss = L1 between the composited patch and the ground truth
composited on the same colour (LPIPS-VGG would need weights that are not shipped: --lpips-weights is refused). Adam (0.9, 0.999) at 5e-4 for the
three groups, lr x 0.1^(step / steps). Checkpoints every --ckpt-every steps (resume with the same command).

  tools/hvr-tools fit_avatar CACHE --init INIT.avatar.safetensors -o OUT.avatar.safetensors [--steps 3000] [--frames 4]

The output keeps every other tensor of INIT (geometry, PairOF, M_shape) and its metadata.
"""
import argparse
import glob
import json
import os
import sys
import time

import numpy as np
import torch

if not __package__:  # run by path: the relative imports below need the package
    raise SystemExit("run fit_avatar as a module of hvrtools: tools/hvr-tools fit_avatar ARGS")
from . import st
from .model import ColorNetwork, ImplicitNet
from . import EDIT_GROUPS, loop
from .metrics import psnr, ssim



class Frame:
    """One cached frame, samples sorted by pixel with CSR offsets."""

    def __init__(self, path, min_weight=0.0):
        t, meta = st.read(path)
        self.name = meta.get("file_name", os.path.basename(path))
        self.S = t["mask"].shape[0]
        keep = np.nonzero(t["w"] > min_weight)[0]
        order = keep[np.argsort(t["pixel"][keep], kind="stable")]
        self.pixel = t["pixel"][order].astype(np.int64)
        self.w = torch.tensor(t["w"][order])
        self.D = torch.tensor(t["D"][order])
        self.knn = torch.tensor(t["knn"][order].astype(np.int64))
        self.idw = torch.tensor(t["idw"][order])
        counts = np.bincount(self.pixel, minlength=self.S * self.S)
        self.start = np.concatenate([[0], np.cumsum(counts)])
        self.rgb = torch.tensor(t["rgb"]).view(-1, 3)
        self.mask = torch.tensor(t["mask"]).view(-1)
        self.alpha = torch.tensor(t["alpha"]).view(-1)
        self.ray = torch.tensor(t["ray_mask"]).view(-1) > 0
        self.pose = torch.tensor(t["full_pose"])
        self.gt_albedo = torch.tensor(t["gt_albedo"]).view(-1, 3) if "gt_albedo" in t else None
        self.gt_shading = torch.tensor(t["gt_shading"]).view(-1, 3)[:, 0] if "gt_shading" in t else None
        self.gt_palm = torch.tensor(t["gt_palm"]).view(-1, 3)[:, 0] if "gt_palm" in t else None
        self.gt_shading_lit = torch.tensor(t["gt_shading_lit"]).view(-1, 3)[:, 0] if "gt_shading_lit" in t else None
        self.gt_shadow = torch.tensor(t["gt_shadow"]).view(-1, 3)[:, 0] > 0.5 if "gt_shadow" in t else None
        # the shading without one edit group's cast shadows (hvr synth's shading_without_<group>/)
        self.gt_without = {g: torch.tensor(t[f"gt_shading_without_{g}"]).view(-1, 3)[:, 0]
                           for g in EDIT_GROUPS if f"gt_shading_without_{g}" in t}
        self.on = np.nonzero(t["mask"].reshape(-1) > 0)[0]
        self.off = np.nonzero((t["mask"].reshape(-1) == 0) & (t["ray_mask"].reshape(-1) > 0))[0]

    def samples_of(self, pixels):
        """Sample indices of `pixels` (array) and, per sample, the position of its pixel in `pixels`."""
        s, e = self.start[pixels], self.start[pixels + 1]
        n = e - s
        owner = np.repeat(np.arange(len(pixels)), n)
        idx = np.repeat(s - np.concatenate([[0], np.cumsum(n)[:-1]]), n) + np.arange(n.sum())
        return torch.tensor(idx), torch.tensor(owner)


def patch(frame, size, rng, ratio=0.8):
    S = frame.S
    pool = frame.on if (rng.random() < ratio or len(frame.off) == 0) and len(frame.on) else frame.off
    c = int(pool[rng.integers(len(pool))]) if len(pool) else rng.integers(S * S)
    cy, cx = divmod(c, S)
    y0 = min(max(cy - size // 2, 0), S - size)
    x0 = min(max(cx - size // 2, 0), S - size)
    yy, xx = np.meshgrid(np.arange(y0, y0 + size), np.arange(x0, x0 + size), indexing="ij")
    return (yy * S + xx).reshape(-1)


class Self(torch.nn.Module):
    """The trainable appearance of an avatar, initialised from its tensors (reference key names)."""

    def __init__(self, t):
        super().__init__()
        self.color_dict = torch.nn.Parameter(torch.tensor(t["color_dict"].astype(np.float32)))
        self.register_buffer("anchor_embed", torch.tensor(t["anchor_embed"].astype(np.float32)))
        self.color_network = ColorNetwork(t["color_dict"].shape[1], t["color_network.lin0.weight_v"].shape[0] if "color_network.lin0.weight_v" in t
                                          else t["color_network.lin0.weight"].shape[0])
        d_in = t["shadow_network.lin0.weight"].shape[1]
        self.shadow_network = ImplicitNet(d_in, [t["shadow_network.lin0.weight"].shape[0]] * 4, 1)
        own = self.state_dict()
        for k in own:
            if k in t:
                own[k].copy_(torch.tensor(t[k].astype(np.float32)))
            elif k.endswith(".weight_g") or k.endswith(".weight_v"):
                base = k.rsplit(".", 1)[0]
                W = torch.tensor(t[base + ".weight"].astype(np.float32))
                own[k].copy_(W.norm(dim=1, keepdim=True) if k.endswith("_g") else W)
            else:
                raise KeyError(f"init avatar has no tensor '{k}'")

    def forward(self, D, knn, idw, pose):
        feat = (idw[..., None] * self.color_dict[knn]).sum(1)
        albedo = self.color_network(feat)
        pe = (idw[..., None] * self.anchor_embed[knn]).sum(1)
        u = torch.cat([D, pe, pose], -1)
        s = torch.sigmoid(self.shadow_network(u))[:, 0]
        return albedo, s


def composite(model, frame, pixels, bg, shadow_bones=()):
    """Composited rgb (P,3), albedo (P,3) and illumination (P) of `pixels` of `frame` on background bg;
    `shadow_bones`: the shadow edit (their directed occupancy set to 0, as hvr's --shadow-bones)."""
    idx, owner = frame.samples_of(pixels)
    P = len(pixels)
    D = frame.D[idx]
    if shadow_bones:
        D[:, list(shadow_bones)] = 0
    alb, s = model(D, frame.knn[idx], frame.idw[idx], frame.pose[None].expand(len(idx), 48))
    w = frame.w[idx]
    rgb = torch.zeros(P, 3).index_add(0, owner, w[:, None] * alb * s[:, None])
    albedo = torch.zeros(P, 3).index_add(0, owner, w[:, None] * alb)
    illum = torch.zeros(P).index_add(0, owner, w * s)
    A = frame.alpha[pixels]
    ray = frame.ray[pixels].float()[:, None]
    rgb = (rgb + (1 - A)[:, None] * bg) * ray + bg * (1 - ray)
    return rgb, albedo, illum


def ground_truth(frame, pixels, bg):
    m = (frame.mask[pixels] * frame.ray[pixels].float())[:, None]
    return frame.rgb[pixels] * m + bg * (1 - m)


def compact(t):
    """Smaller files, same renders: drop all-zero pose blend shapes and a vert_dict equal to PE6 of the
    template (the loader recomputes both), int16 face/vertex indices, float16 texture codes and joint
    regressor (joints move by micrometres)."""
    from .model import nerf_pe
    t = dict(t)
    if "smpl_body.posedirs" in t and not np.any(t["smpl_body.posedirs"]):
        del t["smpl_body.posedirs"]
    if "deformer.vert_dict" in t:
        pe = nerf_pe(torch.tensor(t["smpl_body.v_template"], dtype=torch.float32), 6)[None].numpy()
        if pe.shape == t["deformer.vert_dict"].shape and np.abs(pe - t["deformer.vert_dict"]).max() < 1e-6:
            del t["deformer.vert_dict"]
    for k in ("smpl_body.faces_tensor", "smpl_body.coap.partitioner.tight_face_tensor", "smpl_body.coap.partitioner.extended_face_tensor",
              "smpl_body.coap.partitioner.tight_vert_selector"):
        if k in t and t[k].size and t[k].max() < 32768:
            t[k] = t[k].astype(np.int16)
    t["color_dict"] = t["color_dict"].astype(np.float16)
    t["smpl_body.J_regressor"] = t["smpl_body.J_regressor"].astype(np.float16)
    return t


def save(model, init_t, meta, path, extra_meta):
    out = dict(init_t)
    sd = {k: v.detach() for k, v in model.state_dict().items()}
    for k, v in sd.items():
        if k.endswith(".weight_v"):
            base = k[:-len(".weight_v")]
            g = sd[base + ".weight_g"]
            out[base + ".weight"] = (g * v / v.norm(dim=1, keepdim=True)).numpy()
            out.pop(base + ".weight_g", None)
            out.pop(base + ".weight_v", None)
        elif not k.endswith(".weight_g"):
            out[k] = v.numpy()
    m = dict(meta)
    m.update(extra_meta)
    st.write(path + ".tmp", compact(out), m)
    os.replace(path + ".tmp", path)


def evaluate(model, frames, shadow_bones=(13, 14, 15), pictures=None):
    """Held-out metrics from the recorded samples (the C++ renderer's geometry, SELF in PyTorch):
    full-crop PSNR and SSIM on black (reference 10.4: 8-bit quantised, ray mask), the IoU of the alpha
    (> 0.5) with the mask, albedo PSNR inside the GT mask, correlation of the illumination layer with the shading ground truth inside the mask (with and,
    where the video has a key light, without its cast shadows), and the shadow edit (directed occupancy of
    `shadow_bones` set to 0, as hvr's --shadow-bones) on the palm, on the palm's cast-shadow pixels and on
    the pixels outside every cast shadow."""
    ps, ss, pa, cs, cs_lit, edit_palm, edit_rest, edit_shadow, edit_lit, iou = [], [], [], [], [], [], [], [], [], []
    edit_target = []

    def corr(x, y):
        a, b = x - x.mean(), y - y.mean()
        return float((a * b).sum() / (a.norm() * b.norm() + 1e-12))

    rows = []
    q = lambda x: torch.round(x.clamp(0, 1) * 255) / 255  # noqa: E731
    with torch.no_grad():
        for i, fr in enumerate(frames):
            S = fr.S
            pix = np.arange(S * S)
            bg = torch.zeros(3)
            rgb, albedo, illum = composite(model, fr, pix, bg)
            gt = ground_truth(fr, pix, bg)
            ps.append(psnr(q(rgb), q(gt)))
            ss.append(ssim(q(rgb).view(S, S, 3), q(gt).view(S, S, 3)))
            m = (fr.mask > 0) & fr.ray
            covered = (fr.alpha > 0.5) & fr.ray
            iou.append(float((covered & m).sum()) / max(float((covered | m).sum()), 1.0))
            if fr.gt_albedo is not None and m.any():
                pa.append(psnr(albedo[m], fr.gt_albedo[m]))
            if fr.gt_shading is not None and m.any():
                cs.append(corr(illum[m], fr.gt_shading[m]))
            if fr.gt_shading_lit is not None and m.any():
                cs_lit.append(corr(illum[m], fr.gt_shading_lit[m]))
            _, _, illum_edit = composite(model, fr, pix, bg, shadow_bones)
            if fr.gt_palm is not None:
                palm = (fr.gt_palm > 0.5) & m
                rest = m & ~palm
                if palm.any():
                    edit_palm.append(float((illum_edit[palm] - illum[palm]).mean()))
                if rest.any():
                    edit_rest.append(float((illum_edit[rest] - illum[rest]).mean()))
                if fr.gt_shadow is not None:
                    shadowed, lit = palm & fr.gt_shadow, m & ~fr.gt_shadow
                    if shadowed.sum() >= 20:  # frames with a cast shadow on the palm
                        edit_shadow.append(float((illum_edit[shadowed] - illum[shadowed]).mean()))
                        if "thumb" in fr.gt_without and tuple(shadow_bones) == EDIT_GROUPS["thumb"]:
                            edit_target.append(float((fr.gt_without["thumb"][shadowed] - fr.gt_shading[shadowed]).mean()))
                    if lit.any():
                        edit_lit.append(float((illum_edit[lit] - illum[lit]).mean()))
            if pictures is not None and i < 4:
                rows.append(torch.cat([gt.view(S, S, 3), rgb.view(S, S, 3), albedo.view(S, S, 3), illum.view(S, S, 1).expand(S, S, 3),
                                       illum_edit.view(S, S, 1).expand(S, S, 3),
                                       (fr.gt_albedo if fr.gt_albedo is not None else torch.zeros(S * S, 3)).view(S, S, 3),
                                       (fr.gt_shading if fr.gt_shading is not None else torch.zeros(S * S)).view(S, S, 1).expand(S, S, 3) *
                                       m.view(S, S, 1)], 1))
    if rows:
        from PIL import Image
        img = (torch.cat(rows, 0).clamp(0, 1) * 255).round().byte().numpy()
        Image.fromarray(img).save(pictures)
    f = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
    res = {"psnr": f(ps), "ssim": f(ss), "mask_iou": f(iou), "albedo_psnr": f(pa), "illum_corr": f(cs), "shadow_edit_palm": f(edit_palm),
           "shadow_edit_rest": f(edit_rest)}
    if cs_lit:
        res.update({"illum_corr_lit": f(cs_lit), "shadow_edit_palm_shadowed": f(edit_shadow), "shadow_edit_unshadowed": f(edit_lit),
                    "shadowed_palm_frames": float(len(edit_shadow))})
    if edit_target:
        res["shadow_edit_palm_shadowed_truth"] = f(edit_target)
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("cache", help="hvr prepare output (train/ and optionally val/ with frame_*.safetensors)")
    ap.add_argument("--init", required=True)
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--frames", type=int, default=4, help="frames per optimiser step (two patches each)")
    ap.add_argument("--patch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--ckpt-every", type=int, default=200)
    ap.add_argument("--eval-every", type=int, default=0, help="held-out evaluation every n steps (0: at the end)")
    ap.add_argument("--pictures", help="PNG of up to 4 held-out frames: GT, render, albedo, illumination, illumination with the\n"
                    "thumb shadow edit, GT albedo, GT shading")
    ap.add_argument("--illum-bias", type=lambda v: None if v == "none" else float(v), default=1.0,
                    help="restart M_illum's output layer at sigmoid(b) (~0.73 for 1); 'none' keeps the init avatar's")
    ap.add_argument("--min-weight", type=float, default=1e-3,
                    help="train on recorded samples above this compositing weight (1e-3 keeps ~99.8%% of the weight, ~70%% of the samples)")
    ap.add_argument("--shading-weight", type=float, default=0.0,
                    help="also fit the illumination layer to the video's shading ground truth (L1 inside the mask, this weight);\n"
                    "only for synthetic videos, which have it (hvr synth's shading/): 0, the default, is the paper's RGB-only recipe")
    ap.add_argument("--edit-weight", type=float, default=0.0,
                    help="also fit the illumination with a shadow edit's bones' D set to 0 to the shading without their cast shadows "
                         "(synthetic videos from hvr synth only; docs/editing.md)")
    ap.add_argument("--lpips-weights", help="LPIPS-VGG weights (not shipped; see docs/training.md)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.lpips_weights:
        sys.exit("fit_avatar.py: LPIPS needs torchvision's VGG-16 and the v0.1 linear heads; this build has no LPIPS module yet")
    train = [Frame(p, args.min_weight) for p in sorted(glob.glob(os.path.join(args.cache, "train", "frame_*.safetensors")))]
    load_val = lambda: [Frame(p) for p in sorted(glob.glob(os.path.join(args.cache, "val", "frame_*.safetensors")))]  # noqa: E731
    val = load_val() if args.eval_every else []
    if not train:
        sys.exit(f"fit_avatar.py: no frames in {args.cache}/train (run hvr prepare first)")
    if args.edit_weight and any(not f.gt_without for f in train):
        sys.exit(f"fit_avatar.py: --edit-weight needs the shadings without the edit groups' cast shadows (hvr synth's "
                 f"shading_without_*/, cached by hvr prepare), and {args.cache}/train has frames without them")
    if args.shading_weight and any(f.gt_shading is None for f in train):
        sys.exit(f"fit_avatar.py: --shading-weight needs shading ground truth, and {args.cache}/train has frames without it")
    init_t, meta = st.read(args.init)
    model = Self(init_t)
    if args.illum_bias is not None:
        # M_illum's output layer restarted near sigmoid(illum_bias): the IGR geometric init (bias -1,
        # weights sqrt(pi)/sqrt(in)) drives the sigmoid into saturation at s ~ 1, where it has no gradient and
        # everything ends up in the albedo (measured: illumination layer ~1, correlation with shading 0.28).
        with torch.no_grad():
            model.shadow_network.lin4.weight.normal_(0.0, 1e-4)
            model.shadow_network.lin4.bias.fill_(args.illum_bias)
    opt = torch.optim.Adam([{"params": [model.color_dict]}, {"params": model.color_network.parameters()},
                            {"params": model.shadow_network.parameters()}], lr=args.lr, betas=(0.9, 0.999))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.1 ** (s / max(args.steps, 1)))
    ckpt = args.out + ".resume.pt"
    s = loop.resume(ckpt, model, opt, sched, "the SELF fit")
    start, hist = s["step"], s.get("hist", [])
    nsamp = sum(len(f.pixel) for f in train)
    print(f"{len(train)} training frames ({nsamp / len(train):.0f} shaded samples per frame); steps {start}..{args.steps}")
    t0 = time.time()
    for step in range(start, args.steps):
        rng = np.random.default_rng([args.seed, step])
        preds, gts, shade_err, edit_err, edit_changed = [], [], [], [], []
        for _ in range(args.frames):
            fr = train[rng.integers(len(train))]
            bg = torch.tensor(rng.random(3), dtype=torch.float32)
            for _ in range(2):
                pix = patch(fr, args.patch, rng)
                rgb, _, illum = composite(model, fr, pix, bg)
                preds.append(rgb)
                gts.append(ground_truth(fr, pix, bg))
                on = (fr.mask[pix] > 0) & fr.ray[pix]
                if args.shading_weight:
                    shade_err.append((illum[on] - fr.gt_shading[pix][on]).abs())
                if args.edit_weight and fr.gt_without:
                    # the shadow edit's counterfactual: one group's D set to 0 against the shading
                    # without that group's cast shadows
                    g = sorted(fr.gt_without)[rng.integers(len(fr.gt_without))]
                    _, _, illum_edit = composite(model, fr, pix, bg, EDIT_GROUPS[g])
                    target = fr.gt_without[g][pix]
                    # the pixels the edit should change (by more than 2/255) and the others, as two
                    # means: the cast shadows are a few % of the pixels and would vanish in one mean
                    changed = (target - fr.gt_shading[pix]).abs() > 2 / 255
                    err = (illum_edit - target).abs()
                    edit_err.append(err[on & ~changed])
                    edit_changed.append(err[on & changed])
        l1 = (torch.cat(preds) - torch.cat(gts)).abs().mean()
        loss = l1 + args.shading_weight * torch.cat(shade_err).mean() if shade_err else l1
        if edit_err:
            loss = loss + args.edit_weight * torch.cat(edit_err).mean()
            changed = torch.cat(edit_changed)
            if len(changed):
                loss = loss + args.edit_weight * changed.mean()
        loop.step(opt, sched, loss)
        hist.append(float(l1))
        done = step + 1
        if done % 25 == 0 or done == args.steps:
            print(f"step {done}/{args.steps}  l1 {np.mean(hist[-25:]):.4f}  lr {sched.get_last_lr()[0]:.2e}  {loop.eta(t0, done, start, args.steps)}",
                  flush=True)
        if done % args.ckpt_every == 0 or done == args.steps:
            loop.save_checkpoint(ckpt, done, model, opt, sched, hist=hist)
        if val and args.eval_every and done % args.eval_every == 0:
            print(f"  held-out: {evaluate(model, val)}", flush=True)
    val = load_val()  # read at the end: the held-out split may still be being prepared while training runs
    res = evaluate(model, val, pictures=args.pictures) if val else {}
    if res:
        print(f"held-out ({len(val)} frames): PSNR {res['psnr']:.2f} dB, SSIM {res['ssim']:.4f}, mask IoU of the alpha {res['mask_iou']:.3f}, albedo PSNR {res['albedo_psnr']:.2f} dB, "
              f"illumination/shading correlation {res['illum_corr']:.3f}; shadow edit (bones 13-15 masked): mean illumination change "
              f"palm {res['shadow_edit_palm']:+.4f}, elsewhere {res['shadow_edit_rest']:+.4f}")
        if "illum_corr_lit" in res:
            print(f"  key light: correlation with the shading without cast shadows {res['illum_corr_lit']:.3f}; shadow edit on the palm's "
                  f"cast-shadow pixels {res['shadow_edit_palm_shadowed']:+.4f} ({res['shadowed_palm_frames']:.0f} frames), "
                  f"outside every cast shadow {res['shadow_edit_unshadowed']:+.4f}")
        if "shadow_edit_palm_shadowed_truth" in res:
            print(f"  the same in the ground truth (the shading without the thumb's cast shadows): {res['shadow_edit_palm_shadowed_truth']:+.4f}")
        with open(args.out + ".eval.json", "w") as f:
            json.dump({"frames": len(val), **res}, f, indent=1)
    l1_first = float(np.mean(hist[:25])) if hist else float("nan")
    l1_last = float(np.mean(hist[-25:])) if hist else float("nan")
    shading = f", --shading-weight {args.shading_weight:g}" if args.shading_weight else ""
    shading += f", --edit-weight {args.edit_weight:g}" if args.edit_weight else ""
    save(model, init_t, meta, args.out, {"source": f"tools/hvrtools/fit_avatar.py ({args.steps} steps on {len(train)} frames{shading})",
                                         "fit_l1": f"{l1_last:.5f}", **{f"heldout_{k}": f"{v:.4f}" for k, v in res.items()}})
    print(f"wrote {args.out} (l1 {l1_first:.4f} -> {l1_last:.4f}, {time.time() - t0:.0f} s)")
    return {"l1_first": l1_first, "l1_last": l1_last, **res}


if __name__ == "__main__":
    main()
