"""The HandAvatar forward pass in PyTorch, written from ../shared/design/handavatar-reference.md with
torch's own layers (nn.Linear, nn.Softplus(beta=100), weight_norm). It is hvr's independent reference
for tests and the model the trainer (tools/) builds on. CPU; float32.

State-dict key names follow the reference checkpoint (section 7.1), so `hvr import official` and
`Avatar::load` read what this module saves.
"""
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .kinematics import blend, rodrigues, skinning_transforms, world_transforms

PAIRS = [(0, 1), (1, 2), (2, 3), (0, 4), (4, 5), (5, 6), (0, 7), (7, 8), (8, 9), (0, 10), (10, 11), (11, 12),
         (0, 13), (13, 14), (14, 15)]
MANO_PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]


def nerf_pe(x, n_freq, include_input=True):
    """[x, sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x), cos(2^(L-1) x)] (no pi factor)."""
    out = [x] if include_input else []
    for l in range(n_freq):
        f = 2.0 ** l
        out += [torch.sin(f * x), torch.cos(f * x)]
    return torch.cat(out, -1)


class ResnetBlockFC(nn.Module):
    def __init__(self, size_in, size_out, size_h):
        super().__init__()
        self.fc_0 = nn.Linear(size_in, size_h)
        self.fc_1 = nn.Linear(size_h, size_out)
        self.shortcut = nn.Linear(size_in, size_out, bias=False)

    def forward(self, x):
        return self.shortcut(x) + self.fc_1(F.relu(self.fc_0(F.relu(x))))


class ResnetPointnet(nn.Module):
    """fc_pos -> block_0 -> [cat max-pool -> block_1, block_3, block_4] -> (pool) -> fc_c(relu)."""

    def __init__(self, in_dim, hidden=64, out_dim=64, pool=True):
        super().__init__()
        self.pool = pool
        self.fc_pos = nn.Linear(in_dim, 2 * hidden)
        self.block_0 = ResnetBlockFC(2 * hidden, hidden, hidden)
        self.block_1 = ResnetBlockFC(2 * hidden, hidden, hidden)
        self.block_3 = ResnetBlockFC(2 * hidden, hidden, hidden)
        self.block_4 = ResnetBlockFC(2 * hidden, hidden, hidden)
        self.fc_c = nn.Linear(hidden, out_dim)

    def forward(self, p):  # (B, N, in)
        net = self.block_0(self.fc_pos(p))
        for blk in (self.block_1, self.block_3, self.block_4):
            pooled = net.max(dim=1, keepdim=True)[0].expand_as(net)
            net = blk(torch.cat([net, pooled], -1))
        if self.pool:
            net = net.max(dim=1)[0]
        return self.fc_c(F.relu(net))


class ImplicitNet(nn.Module):
    """IGR-style MLP: Softplus(beta=100) hidden layers, skip input at layer 2 ([h, x] / sqrt 2)."""

    def __init__(self, d_in, dims, d_out, skip_in=(2,)):
        super().__init__()
        dims = [d_in] + list(dims) + [d_out]
        self.num_layers = len(dims)
        self.skip_in = skip_in
        for l in range(self.num_layers - 1):
            out = dims[l + 1] - d_in if (l + 1) in skip_in else dims[l + 1]
            setattr(self, f"lin{l}", nn.Linear(dims[l], out))
        self.act = nn.Softplus(beta=100)

    def forward(self, x):
        inp = x
        for l in range(self.num_layers - 1):
            if l in self.skip_in:
                x = torch.cat([x, inp], -1) / math.sqrt(2)
            x = getattr(self, f"lin{l}")(x)
            if l < self.num_layers - 2:
                x = self.act(x)
        return x


class ColorNetwork(nn.Module):
    """M_albedo: weight-normed 128 -> 256 x4 (ReLU) -> 3, sigmoid."""

    def __init__(self, d_feature=128, d_hidden=256, n_layers=4):
        super().__init__()
        dims = [d_feature] + [d_hidden] * n_layers + [3]
        self.n = len(dims) - 1
        for l in range(self.n):
            setattr(self, f"lin{l}", nn.utils.weight_norm(nn.Linear(dims[l], dims[l + 1])))

    def forward(self, x):
        for l in range(self.n):
            x = getattr(self, f"lin{l}")(x)
            if l < self.n - 1:
                x = F.relu(x)
        return torch.sigmoid(x)


class Deformer(nn.Module):
    """M_shape: [PE6(template) 39, theta' 45] -> 4 x 128 ReLU -> 3 (metres)."""

    def __init__(self, vert_dict, width=128):
        super().__init__()
        self.register_buffer("vert_dict", vert_dict)
        d = vert_dict.shape[-1] + 45
        self.lin0 = nn.Linear(d, width)
        self.lin1 = nn.Linear(width, width)
        self.lin2 = nn.Linear(width, width)
        self.lin3 = nn.Linear(width, width)
        self.lin4 = nn.Linear(width, 3)

    def forward(self, theta):
        V = self.vert_dict.shape[1]
        x = torch.cat([self.vert_dict[0], theta[None].expand(V, 45)], -1)
        for l in range(4):
            x = F.relu(getattr(self, f"lin{l}")(x))
        return self.lin4(x)


def masked_softmax(v, dim, sigma):
    m = (v > 0).to(v.dtype)
    e = torch.exp(v / sigma) * m
    return (v * e).sum(dim) / (e.sum(dim) + 1e-5)


class HandAvatar(nn.Module):
    """Buffers (MANO-HD, partition, anchors) and the five networks under the reference key names."""

    def __init__(self, hd, part, anchors, anchor_pe_freq=3):
        super().__init__()
        V = hd["v_template"].shape[0]
        sb = nn.Module()
        sb.register_buffer("v_template", torch.tensor(hd["v_template"], dtype=torch.float32))
        sb.register_buffer("faces_tensor", torch.tensor(hd["faces"], dtype=torch.int32))
        sb.register_buffer("J_regressor", torch.tensor(hd["J_regressor"], dtype=torch.float32))
        sb.register_buffer("posedirs", torch.tensor(hd["posedirs"], dtype=torch.float32))
        sb.register_buffer("parents", torch.tensor(MANO_PARENTS, dtype=torch.int64))
        sb.register_buffer("lbs_weights", torch.tensor(hd["weights"], dtype=torch.float32))
        sb.register_buffer("transl", torch.zeros(1, 3))
        coap = nn.Module()
        coap.register_buffer("connect", torch.tensor(PAIRS, dtype=torch.int64).view(-1))
        pt = nn.Module()
        for k, v in part.items():
            pt.register_buffer(k, torch.tensor(v))
        for k in ("sample_face_tensor", "w0", "w1", "w2", "sample_points"):
            pt.register_buffer(k, torch.tensor(anchors[k]))
        coap.partitioner = pt
        coap.part_encoder = ResnetPointnet(6, 64, 64, pool=True)
        coap.local_encoder = ResnetPointnet(67, 64, 64, pool=False)
        coap.decoder = ImplicitNet(64, [128] * 4, 1)
        sb.coap = coap
        self.smpl_body = sb
        A = anchors["sample_points"].shape[0]
        self.color_dict = nn.Parameter(torch.randn(A, 128))
        self.register_buffer("anchor_embed", nerf_pe(10 * torch.tensor(anchors["sample_points"]), anchor_pe_freq))
        self.color_network = ColorNetwork()
        vert_dict = nerf_pe(torch.tensor(hd["v_template"], dtype=torch.float32), 6)[None]
        self.deformer = Deformer(vert_dict)
        d_in = 16 + self.anchor_embed.shape[1] + 48
        self.shadow_network = ImplicitNet(d_in, [256] * 4, 1)
        self.sigma, self.soft_beta, self.bbox_padding, self.scale, self.center = 0.05, 0.05, 2.0, 10.0, 4
        self.seal_loop = list(hd.get("seal_loop", []))
        self.distal = [333, 444, 672, 555, 744] if V > 744 else [0, 0, 0, 0, 0]

    # -- per frame -------------------------------------------------------------------------------
    @torch.no_grad()
    def frame(self, theta_offset, root, part_samples=None, generator=None):
        sb = self.smpl_body
        V = sb.v_template.shape[0]
        theta = torch.as_tensor(theta_offset, dtype=torch.float32)
        root = torch.as_tensor(root, dtype=torch.float32)
        full_pose = torch.cat([root, theta])
        vs = sb.v_template + self.deformer(theta)
        vs = vs - (sb.J_regressor @ vs)[self.center] + (sb.J_regressor @ sb.v_template)[self.center]
        J = sb.J_regressor @ vs
        R = rodrigues(full_pose.view(16, 3), reference=True)
        feat = (R[1:] - torch.eye(3)).reshape(-1)
        vp = vs + (feat @ sb.posedirs).view(V, 3)
        G = world_transforms(R, J, sb.parents)
        pj = G[:, :3, 3]
        v = blend(sb.lbs_weights, skinning_transforms(G, J), vp)
        c = pj[self.center]
        v = (v - c) * self.scale + sb.transl[0]
        joints = (pj - c) * self.scale + sb.transl[0]
        seal = v[self.seal_loop].mean(0, keepdim=True) if self.seal_loop else torch.zeros(1, 3)
        posed = torch.cat([v, seal])
        joints21 = torch.cat([joints, posed[self.distal]])
        GR = G[:, :3, :3]
        B = torch.zeros(16, 4, 4)
        B[:, :3, :3] = GR.transpose(1, 2)
        B[:, :3, 3] = -(GR.transpose(1, 2) @ joints[:, :, None])[:, :, 0]
        B[:, 3, 3] = 1
        pt = sb.coap.partitioner
        centers, sizes = [], []
        for k in range(16):
            q = (posed[pt.tight_vert_selector[k]] - joints[k]) @ GR[k]
            lo, hi = q.min(0)[0], q.max(0)[0]
            centers.append((lo + hi) / 2)
            sizes.append((hi - lo).abs() * self.bbox_padding)
        if part_samples is None:
            part_samples = self.sample_parts(posed, GR, joints, generator)
        z = sb.coap.part_encoder(torch.as_tensor(part_samples, dtype=torch.float32))
        f = pt.sample_face_tensor
        anchors = pt.w0[0][:, None] * posed[f[:, 0]] + pt.w1[0][:, None] * posed[f[:, 1]] + pt.w2[0][:, None] * posed[f[:, 2]]
        return dict(shaped=vs, posed=posed, joints=joints21, full_pose=full_pose, bone_trans=B, R=GR, J=joints,
                    box_c=torch.stack(centers), box_s=torch.stack(sizes), z=z, part_samples=part_samples, anchors=anchors)

    def sample_parts(self, posed, GR, joints, gen, n_tight=128, n_ext=128):
        pt = self.smpl_body.coap.partitioner
        out = torch.zeros(16, n_tight + n_ext, 6)
        for k in range(16):
            cols = []
            for faces, n in ((pt.tight_face_tensor[k], n_tight), (pt.extended_face_tensor[k], n_ext)):
                faces = faces[(faces >= 0).all(1)].long()
                a, b, c = posed[faces[:, 0]], posed[faces[:, 1]], posed[faces[:, 2]]
                area = torch.cross(b - a, c - a, dim=1).norm(dim=1) / 2
                idx = torch.multinomial(area, n, replacement=True, generator=gen)
                u = torch.rand(n, 1, generator=gen)
                v = torch.rand(n, 1, generator=gen)
                su = u.sqrt()
                p = (1 - su) * a[idx] + su * (1 - v) * b[idx] + su * v * c[idx]
                nrm = F.normalize(torch.cross(b[idx] - a[idx], c[idx] - b[idx], dim=1), dim=1)
                cols.append(torch.cat([(p - joints[k]) @ GR[k], nrm @ GR[k]], 1))
            out[k] = torch.cat(cols, 0)
        return out

    # -- per sample ------------------------------------------------------------------------------
    @torch.no_grad()
    def pairof(self, fr, x):
        return self.pairof_grad(fr, x)

    def pairof_grad(self, fr, x, z=None):
        """PairOF at points x (N,3) of frame `fr`; differentiable in the networks (and in z when given)."""
        z = fr["z"] if z is None else z
        coap = self.smpl_body.coap
        N = x.shape[0]
        q = torch.einsum("nkj,kji->nki", x[:, None, :] - fr["J"][None], fr["R"])  # R^T (x - J)
        inside = ((q - fr["box_c"][None]).abs() < fr["box_s"][None] / 2).all(-1)
        val = torch.zeros(N, 15, 16)
        sval = torch.zeros(N, 15, 16)
        for c, (a, b) in enumerate(PAIRS):
            idx = (inside[:, a] | inside[:, b]).nonzero()[:, 0]
            if len(idx) == 0:
                continue
            n = len(idx)
            ua = torch.cat([z[a][None].expand(n, 64), q[idx, a]], -1)
            ub = torch.cat([z[b][None].expand(n, 64), q[idx, b]], -1)
            feat = coap.local_encoder(torch.stack([ua, ub], 1))
            f = coap.decoder(feat)[..., 0]
            val[idx, c, a] = torch.sigmoid(-f[:, 0])
            val[idx, c, b] = torch.sigmoid(-f[:, 1])
            sval[idx, c, a] = torch.sigmoid(-self.soft_beta * f[:, 0])
            sval[idx, c, b] = torch.sigmoid(-self.soft_beta * f[:, 1])
        P = masked_softmax(val, 1, self.sigma) * inside
        S = masked_softmax(sval, 1, self.sigma) * inside
        occ = masked_softmax(P, 1, self.sigma)
        return occ, P, S, inside

    @torch.no_grad()
    def shade(self, fr, x, D):
        d = torch.cdist(x, fr["anchors"])
        dist, idx = torch.topk(d, 4, dim=1, largest=False)
        dist = dist.clamp(min=1e-4)
        w = 1 / dist
        w = w / w.sum(1, keepdim=True)
        feat = (w[..., None] * self.color_dict[idx]).sum(1)
        albedo = self.color_network(feat)
        pe = (w[..., None] * self.anchor_embed[idx]).sum(1)
        u = torch.cat([D, pe, fr["full_pose"][None].expand(x.shape[0], 48)], -1)
        s = torch.sigmoid(self.shadow_network(u))[:, 0]
        return albedo, s, dist, idx

    @torch.no_grad()
    def render(self, fr, K, Th, box_min, box_max, H, W, bg=(0, 0, 0), n_samples=64, chunk=8192):
        K = np.asarray(K, np.float64)
        i, j = np.meshgrid(np.arange(W), np.arange(H), indexing="xy")
        dirs = np.stack([(i - K[0, 2]) / K[0, 0], (j - K[1, 2]) / K[1, 1], np.ones_like(i, dtype=np.float64)], -1)
        rays_d = dirs.reshape(-1, 3).astype(np.float32)
        rays_o = np.zeros_like(rays_d)
        bounds = np.stack([np.asarray(box_min, np.float32), np.asarray(box_max, np.float32)]) + np.array([[-0.01], [0.01]], np.float32)
        rays_d[np.abs(rays_d) < 1e-5] = 1e-5
        t6 = ((bounds[None] - rays_o[:, None]) / rays_d[:, None]).reshape(-1, 6)
        # the six plane points: plane order (min x, min y, min z, max x, max y, max z)
        p = t6[:, :, None] * rays_d[:, None, :] + rays_o[:, None, :]
        lo, hi = bounds[0] - 1e-6, bounds[1] + 1e-6
        at = ((p >= lo) & (p <= hi)).all(-1)
        mask = at.sum(-1) == 2
        pi = p[mask][at[mask]].reshape(-1, 2, 3)
        nd = np.linalg.norm(rays_d[mask], axis=1)
        d0 = np.linalg.norm(pi[:, 0] - rays_o[mask], axis=1) / nd
        d1 = np.linalg.norm(pi[:, 1] - rays_o[mask], axis=1) / nd
        near, far = np.minimum(d0, d1), np.maximum(d0, d1)
        ro, rd = torch.tensor(rays_o[mask]), torch.tensor(rays_d[mask])
        tv = torch.linspace(0.0, 1.0, n_samples)
        z = torch.tensor(near)[:, None] * (1 - tv) + torch.tensor(far)[:, None] * tv
        x = ro[:, None] + rd[:, None] * z[..., None] - torch.as_tensor(Th, dtype=torch.float32)
        n = x.shape[0]
        xf = x.reshape(-1, 3)
        occ = torch.zeros(xf.shape[0])
        soft = torch.zeros(xf.shape[0], 16)
        for s in range(0, xf.shape[0], chunk):
            o, _, S, _ = self.pairof(fr, xf[s:s + chunk])
            occ[s:s + chunk], soft[s:s + chunk] = o, S
        D = torch.cummax(soft.view(n, n_samples, 16), dim=1)[0].reshape(-1, 16)
        alpha = occ.view(n, n_samples)
        T = torch.cumprod(torch.cat([torch.ones(n, 1), 1 - alpha + 1e-10], -1), -1)[:, :-1]
        w = alpha * T
        alb = torch.zeros(xf.shape[0], 3)
        sh = torch.zeros(xf.shape[0])
        for s in range(0, xf.shape[0], chunk):
            a_, s_, _, _ = self.shade(fr, xf[s:s + chunk], D[s:s + chunk])
            alb[s:s + chunk], sh[s:s + chunk] = a_, s_
        alb = alb.view(n, n_samples, 3)
        sh = sh.view(n, n_samples)
        A = w.sum(1)
        bgt = torch.tensor(bg, dtype=torch.float32) / 255.0
        rgb = (w[..., None] * alb * sh[..., None]).sum(1) + (1 - A[:, None]) * bgt
        albedo = (w[..., None] * alb).sum(1) + (1 - A[:, None]) * bgt
        illum = (w * sh).sum(1)
        out = {k: np.zeros((H * W,) + s, np.float32) for k, s in (("rgb", (3,)), ("albedo", (3,)), ("alpha", ()), ("illum", ()))}
        out["rgb"][:] = np.asarray(bg, np.float32) / 255.0
        out["albedo"][:] = np.asarray(bg, np.float32) / 255.0
        out["rgb"][mask], out["albedo"][mask], out["alpha"][mask], out["illum"][mask] = rgb.numpy(), albedo.numpy(), A.numpy(), illum.numpy()
        out = {k: v.reshape((H, W) + v.shape[1:]) for k, v in out.items()}
        out["ray_mask"] = mask.reshape(H, W)
        out["near"], out["far"] = near, far
        return out
