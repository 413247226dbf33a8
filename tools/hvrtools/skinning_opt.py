#!/usr/bin/python3
"""MANO-HD skinning-weight optimisation (handavatar-reference.md 2.2 / the seed's Table I), on any hand
model in hvr's format: the HD mesh skinned with the optimised weights should stay smooth (uniform
Laplacian), on the surface of the original mesh skinned with its own weights (point-to-surface
distance), with sparse weights (approximate l0, eta 100), plus 0.01 normal consistency.

  tools/hvr-tools skinning_opt BASE.hand.safetensors HD.hand.safetensors OUT_lbs.pth [--steps 300] [--batch 16]

Weights: clamped to [0,1] and renormalised in the forward pass (kept on the simplex); Adam lr 1e-4
x 0.999 per step; batches of augmented poses from tools/hvrtools/pose_prior.py with random global
rotations. Prints the Table I columns (Lap., surface distance in 1e-4 m, l0 %) for the averaged and
the optimised weights on held-out poses; writes the weights as a bare (V,16) tensor, the layout of
the reference `lbs_weights.pth` (so `hvr import official --lbs-weights` takes it).
"""
import argparse
import time

import numpy as np
import torch

if not __package__:  # run by path: the relative imports below need the package
    raise SystemExit("run skinning_opt as a module of hvrtools: tools/hvr-tools skinning_opt ARGS")
from . import st
from .kinematics import blend, rodrigues, skinning_transforms, world_transforms
from .model import MANO_PARENTS
from .pose_prior import sample


def load(path):
    t, _ = st.read(path)
    return {k: torch.tensor(v) for k, v in t.items()}


def lbs(h, W, pose45, root):
    """Batched MANO LBS with zero betas and zero pose blend shapes (the default hand has none)."""
    B = pose45.shape[0]
    V = h["v_template"].float()
    J = h["J_regressor"].float() @ V
    R = rodrigues(torch.cat([root, pose45], 1).view(B * 16, 3), reference=True).view(B, 16, 3, 3)
    G = world_transforms(R, J, MANO_PARENTS)
    return blend(W, skinning_transforms(G, J), V)


def normalise(W):
    W = W.clamp(0, 1)
    return W / W.sum(1, keepdim=True).clamp(min=1e-8)


def point_to_triangles(p, a, b, c):
    """Distances from points p (B,N,3) to their triangles (B,N,K,3 corners): min over K."""
    ab, ac, ap = b - a, c - a, p[:, :, None] - a
    n = torch.cross(ab, ac, dim=-1)
    nn = (n * n).sum(-1, keepdim=True).clamp(min=1e-20)
    # Project onto the plane, then clamp barycentrics (a robust approximation of the exact distance).
    proj = p[:, :, None] - ((ap * n).sum(-1, keepdim=True) / nn) * n
    v0, v1, v2 = ab, ac, proj - a
    d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
    d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
    den = (d00 * d11 - d01 * d01).clamp(min=1e-20)
    v = ((d11 * d20 - d01 * d21) / den).clamp(0, 1)
    w = ((d00 * d21 - d01 * d20) / den).clamp(0, 1)
    s = (v + w).clamp(min=1)
    v, w = v / s, w / s
    q = a + v[..., None] * ab + w[..., None] * ac
    return (p[:, :, None] - q).norm(dim=-1).min(-1)[0]


class Energy:
    def __init__(self, base, hd, k=8):
        self.base, self.hd = base, hd
        F = hd["faces"].long()
        V = hd["v_template"].shape[0]
        edges = torch.cat([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        edges = torch.unique(torch.sort(edges, 1)[0], dim=0)
        self.edges = edges
        deg = torch.zeros(V).index_add_(0, edges[:, 0], torch.ones(len(edges))).index_add_(0, edges[:, 1], torch.ones(len(edges)))
        self.deg = deg.clamp(min=1)
        # Candidate original faces per HD vertex (k nearest face centroids at rest).
        bF = base["faces"].long()
        cen = base["v_template"][bF].mean(1)
        d = torch.cdist(hd["v_template"].float(), cen.float())
        self.cand = torch.topk(d, k, dim=1, largest=False)[1]
        self.bF = bF
        # Face adjacency (pairs of faces sharing an edge) for normal consistency.
        fe = torch.sort(torch.cat([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), 1)[0]
        fid = torch.arange(len(F)).repeat(3)
        key = fe[:, 0] * V + fe[:, 1]
        order = torch.argsort(key)
        ks, fs = key[order], fid[order]
        same = ks[1:] == ks[:-1]
        self.fpairs = torch.stack([fs[:-1][same], fs[1:][same]], 1)

    def terms(self, W, pose45, root):
        hdv = lbs(self.hd, W, pose45, root)
        with torch.no_grad():
            bv = lbs(self.base, self.base["weights"].float(), pose45, root)
        nb = torch.zeros_like(hdv).index_add_(1, self.edges[:, 0], hdv[:, self.edges[:, 1]]).index_add_(1, self.edges[:, 1], hdv[:, self.edges[:, 0]])
        lap = (hdv - nb / self.deg[None, :, None]).norm(dim=-1).mean()
        tri = bv[:, self.bF[self.cand]]  # B, V, K, 3 corners, 3
        dist = point_to_triangles(hdv, tri[..., 0, :], tri[..., 1, :], tri[..., 2, :])
        surf = (dist ** 2).mean()
        l0 = (1 - torch.exp(-100 * W)).mean()
        F = self.hd["faces"].long()
        fn = torch.nn.functional.normalize(torch.cross(hdv[:, F[:, 1]] - hdv[:, F[:, 0]], hdv[:, F[:, 2]] - hdv[:, F[:, 0]], dim=-1), dim=-1)
        nc = (1 - (fn[:, self.fpairs[:, 0]] * fn[:, self.fpairs[:, 1]]).sum(-1)).mean()
        return lap, surf, l0, nc, dist

    def total(self, W, pose45, root):
        lap, surf, l0, nc, _ = self.terms(W, pose45, root)
        return lap + 5 * surf + 0.01 * l0 + 0.01 * nc


def random_roots(rng, n):
    ax = rng.standard_normal((n, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    return torch.tensor(ax * rng.uniform(0, np.pi, (n, 1)), dtype=torch.float32)


def report(E, W, poses, roots, name):
    with torch.no_grad():
        lap, surf, l0, nc, dist = E.terms(W, poses, roots)
        nz = float((W > 1e-4).float().mean()) * 100
    print(f"  {name:10s}  Lap. {float(lap) * 1e3:8.4f} (1e-3 m)  surface dist. {float(dist.mean()) * 1e4:8.3f} (1e-4 m)  l0 {nz:6.2f} %")
    return float(lap), float(dist.mean()), nz


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("base")
    ap.add_argument("hd")
    ap.add_argument("out")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    base, hd = load(args.base), load(args.hd)
    E = Energy(base, hd)
    W0 = hd["weights"].float()
    Wv = torch.nn.Parameter(W0.clone())
    opt = torch.optim.Adam([Wv], lr=1e-4)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, 0.999)
    held = torch.tensor(sample(np.random.default_rng(1234), 8))
    held_root = torch.zeros(8, 3)
    print("Table I (held-out poses, zero root rotation):")
    r0 = report(E, W0, held, held_root, "averaged")
    t0 = time.time()
    first = None
    for step in range(args.steps):
        poses = torch.tensor(sample(rng, args.batch))
        loss = E.total(normalise(Wv), poses, random_roots(rng, args.batch))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        first = float(loss) if first is None else first
        if step % max(1, args.steps // 10) == 0 or step == args.steps - 1:
            print(f"  step {step:5d}  energy {float(loss):.6f}  ({time.time() - t0:.1f} s)", flush=True)
    W = normalise(Wv.detach())
    with torch.no_grad():
        e0 = float(E.total(W0, held, held_root))
        e1 = float(E.total(W, held, held_root))
    r1 = report(E, W, held, held_root, "optimised")
    print(f"held-out energy {e0:.6f} -> {e1:.6f}; rows sum to 1 within {float((W.sum(1) - 1).abs().max()):.2e}, min weight {float(W.min()):.2e}")
    torch.save(W, args.out)
    print(f"wrote {args.out} ({tuple(W.shape)}); {time.time() - t0:.1f} s")
    return e0, e1, r0, r1


if __name__ == "__main__":
    main()
