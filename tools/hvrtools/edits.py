#!/usr/bin/python3
"""The paper's texture edits (Fig. V) measured through hvr's own renderer on the held-out frames of a
synthetic video (docs/editing.md): light x1.5 and x0.8, an albedo mean shift, the thumb shadow edit
(bones 13-15) and the middle/ring shadow edit (bones 5 and 11).

  tools/hvr-tools edits ROOT --avatar A.avatar.safetensors --base BASE.hand.safetensors --cache CACHE/val -o OUTDIR
      [--split val] [--every 2] [--pictures docs/images/editing]

Renders every held-out frame once per edit with `hvr batch` (the reference loader's crops and cameras,
uncompressed EXR with the rgba, albedo and illum layers), then compares each edit with the unedited
render on the ground-truth regions `hvr prepare` cached: the mask, the palm (bone 0), each pixel's bone
and the key light's cast shadows (`hvr synth`'s shadow/ layer). Writes OUTDIR/edits.json and, with
--pictures, PREFIX_light.png, PREFIX_albedo.png and PREFIX_shadow.png.
"""
import glob
import json
import os
import subprocess
import sys

import numpy as np

if not __package__:  # run by path: the relative imports below need the package
    raise SystemExit("run edits as a module of hvrtools: tools/hvr-tools edits ARGS")
from . import EDIT_GROUPS, REPO, hvr_binary, st
from .evaluate import heldout_arguments, heldout_job, rendered_frames


def _load_exr_reader():
    """The Python client's uncompressed-EXR reader (standalone: numpy only; the package itself needs its
    generated gRPC code)."""
    import importlib.util
    path = os.path.join(REPO, "clients", "python", "src", "hvr_client", "exr.py")
    spec = importlib.util.spec_from_file_location("hvr_exr", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.read_exr


read_exr = _load_exr_reader()

THUMB = list(EDIT_GROUPS["thumb"])
MIDDLE_RING = list(EDIT_GROUPS["middle_ring"])
MIDDLE_RING_BONES = [4, 5, 6, 10, 11, 12]
EDITS = [("none", {}), ("light x1.5", {"light_scale": 1.5}), ("light x0.8", {"light_scale": 0.8}),
         ("albedo shift", {"albedo_shift": [0.08, -0.02, -0.06]}), ("thumb shadow", {"shadow_bones": THUMB}),
         ("middle/ring shadow", {"shadow_bones": MIDDLE_RING})]


def srgb(x):
    x = np.clip(x, 0, None)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def mean(x):
    return float(np.mean(x)) if len(x) else float("nan")


def main():
    ap = heldout_arguments(__doc__)
    ap.add_argument("--pictures", help="path prefix of the PNG figures (e.g. docs/images/editing)")
    ap.add_argument("--min-shadow", type=int, default=20, help="cast-shadow pixels a region needs in a frame to count it")
    args = ap.parse_args()
    cached = sorted(glob.glob(os.path.join(args.cache, "frame_*.safetensors")))
    if not cached:
        sys.exit(f"edits.py: no frames in {args.cache}")
    gt, sources = [], []
    for p in cached:
        t, meta = st.read(p)
        sources.append(meta.get("file_name"))
        for k in ("gt_shadow", "gt_palm", "gt_bone"):
            if k not in t:
                sys.exit(f"edits.py: {p} has no {k}: prepare the cache from a video that `hvr synth` wrote with its key light")
        m = (t["mask"] * t["ray_mask"]) > 0
        g = {"mask": m, "shadow": t["gt_shadow"][..., 0] > 0.5, "palm": t["gt_palm"][..., 0] > 0.5, "bone": np.round(t["gt_bone"]).astype(int),
             "rgb": t["rgb"] * m[..., None]}
        for group in EDIT_GROUPS:  # the shadings the shadow edits should give (hvr synth)
            if f"gt_shading_without_{group}" in t:
                g[f"truth_{group}"] = (t[f"gt_shading_without_{group}"] - t["gt_shading"])[..., 0]
        if meta.get("mirrored") == "1":  # cached as its mirror image: back to the real crop
            g = {k: v[:, ::-1] for k, v in g.items()}
        gt.append(g)
    job = heldout_job(args.root, args.split, args.every, "right", args.base, args.avatar, int(gt[0]["mask"].shape[0]),
                      os.path.join(args.out, "render"))
    job.update({"appearances": [e for _, e in EDITS], "encoding": "none", "layers": ["rgba", "albedo", "illum"]})
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "job.json"), "w") as f:
        json.dump(job, f, indent=1)
    subprocess.run([hvr_binary(), "batch", os.path.join(args.out, "job.json"), "--quiet"], check=True)
    n, k = len(gt), len(EDITS)
    frames = rendered_frames(job["output_dir"], "edits", sources, per_frame=k)
    # Frames are poses x cameras x appearances, the appearance fastest (docs/batch.md).
    layers = [[None] * k for _ in range(n)]
    for idx, r in frames.items():
        ch, _ = read_exr(open(os.path.join(job["output_dir"], r["file"]), "rb").read())
        # Back to the network's sRGB code values (the EXR holds linear light premultiplied by alpha,
        # docs/formats.md "Colour"), where the edits act: c = A x encode(linear / A).
        A = ch["A"].astype(np.float32)[..., None]
        code = lambda x: A * srgb(x / np.maximum(A, 1e-6)) * (A > 0)  # noqa: E731
        rgb = code(np.stack([ch["R"], ch["G"], ch["B"]], -1).astype(np.float32))
        alb = code(np.stack([ch["albedo.R"], ch["albedo.G"], ch["albedo.B"]], -1).astype(np.float32))
        layers[idx // k][idx % k] = {"rgb": rgb, "albedo": alb, "illum": ch["illum.Y"].astype(np.float32), "alpha": ch["A"].astype(np.float32)}
    res = {"frames": n, "edits": {}}
    for e, (name, edit) in enumerate(EDITS[1:], 1):
        d_illum = {"mask": [], "palm_shadowed": [], "unshadowed": [], "middle_ring_shadowed": []}
        bones = tuple(edit.get("shadow_bones", ()))
        group = next((gname for gname, gb in EDIT_GROUPS.items() if gb == bones), None)
        truth = {"palm_shadowed": [], "middle_ring_shadowed": [], "unshadowed": []}  # the same regions in the ground truth
        d_rgb_ratio, d_albedo = [], []
        for i, g in enumerate(gt):
            base, ed = layers[i][0], layers[i][e]
            m = g["mask"] & (base["alpha"] > 0.5)
            di = ed["illum"] - base["illum"]
            d_illum["mask"].append(di[m].mean())
            d_illum["unshadowed"].append(di[m & ~g["shadow"]].mean())
            ps = m & g["shadow"] & g["palm"]
            tr = g.get(f"truth_{group}") if group else None
            if tr is not None:
                truth["unshadowed"].append(tr[m & ~g["shadow"]].mean())
            if ps.sum() >= args.min_shadow:
                d_illum["palm_shadowed"].append(di[ps].mean())
                if tr is not None:
                    truth["palm_shadowed"].append(tr[ps].mean())
            mr = m & g["shadow"] & np.isin(g["bone"], MIDDLE_RING_BONES)
            if mr.sum() >= args.min_shadow:
                d_illum["middle_ring_shadowed"].append(di[mr].mean())
                if tr is not None:
                    truth["middle_ring_shadowed"].append(tr[mr].mean())
            d_rgb_ratio.append(ed["rgb"][m].mean() / max(base["rgb"][m].mean(), 1e-9))
            d_albedo.append((ed["albedo"][m] - base["albedo"][m]).mean(0))
        res["edits"][name] = {"edit": edit, "illum_change": {key: mean(v) for key, v in d_illum.items()},
                              "frames_with": {key: len(v) for key, v in d_illum.items()},
                              "rgb_mean_ratio": mean(d_rgb_ratio), "albedo_mean_change": np.mean(d_albedo, 0).round(4).tolist()}
        if truth["unshadowed"]:
            res["edits"][name]["illum_change_truth"] = {key: mean(v) for key, v in truth.items()}
    with open(os.path.join(args.out, "edits.json"), "w") as f:
        json.dump(res, f, indent=1)
    for name, r in res["edits"].items():
        ic = r["illum_change"]
        print(f"{name:20s} illumination change: mask {ic['mask']:+.4f}, palm cast shadow {ic['palm_shadowed']:+.4f} "
              f"({r['frames_with']['palm_shadowed']} frames), middle/ring cast shadow {ic['middle_ring_shadowed']:+.4f} "
              f"({r['frames_with']['middle_ring_shadowed']} frames), outside cast shadows {ic['unshadowed']:+.4f}; "
              f"rgb mean x{r['rgb_mean_ratio']:.3f}; albedo mean change {r['albedo_mean_change']}")
        if "illum_change_truth" in r:
            t = r["illum_change_truth"]
            print(f"{'':20s} the ground truth (the shading without those bones' cast shadows): palm cast shadow {t['palm_shadowed']:+.4f}, "
                  f"middle/ring cast shadow {t['middle_ring_shadowed']:+.4f}, outside cast shadows {t['unshadowed']:+.4f}")
    if args.pictures:
        pictures(args.pictures, gt, layers)


def pictures(prefix, gt, layers):
    from PIL import Image
    os.makedirs(os.path.dirname(os.path.abspath(prefix)), exist_ok=True)
    # The frames with the most cast shadow on the palm, and on the middle and ring fingers.
    palm_order = np.argsort([-(g["shadow"] & g["palm"] & g["mask"]).sum() for g in gt])
    mr_order = np.argsort([-(g["shadow"] & np.isin(g["bone"], MIDDLE_RING_BONES) & g["mask"]).sum() for g in gt])
    to8 = lambda x: (np.clip(x, 0, 1) * 255).round().astype(np.uint8)  # noqa: E731
    grey = lambda x: np.repeat(x[..., None], 3, -1)  # noqa: E731
    diff = lambda d: np.stack([np.clip(d * 5, 0, 1), np.zeros_like(d), np.clip(-d * 5, 0, 1)], -1)  # noqa: E731  red = brighter, x5

    def save(name, rows):
        Image.fromarray(np.concatenate([np.concatenate(r, 1) for r in rows], 0)).save(f"{prefix}_{name}.png")

    rows = []
    for i in palm_order[:2]:
        L = layers[i]
        rows.append([to8(L[e]["rgb"]) for e in (0, 1, 2)])
    save("light", rows)
    rows = [[to8(layers[i][0]["rgb"]), to8(layers[i][3]["rgb"]), to8(layers[i][0]["albedo"]), to8(layers[i][3]["albedo"])]
            for i in palm_order[:2]]
    save("albedo", rows)
    rows = []
    for i, e in ((palm_order[0], 4), (palm_order[1], 4), (mr_order[0], 5)):
        g, L = gt[i], layers[i]
        region = g["shadow"] & g["mask"]
        rows.append([to8(g["rgb"]), to8(grey(region.astype(np.float32))), to8(L[0]["rgb"]), to8(grey(L[0]["illum"])),
                     to8(grey(L[e]["illum"])), to8(diff(L[e]["illum"] - L[0]["illum"])), to8(L[e]["rgb"])])
    save("shadow", rows)


if __name__ == "__main__":
    main()
