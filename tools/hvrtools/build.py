"""Building the buffers of an avatar from a MANO-HD hand model (reference sections 3.1 and 3.7): the
part partition (tight / extended faces, tight vertices) and the global anchors."""
import numpy as np
from scipy.spatial import cKDTree

from .model import MANO_PARENTS


def partition(hd, extended_dist=0.01):
    W, F, V = hd["weights"], hd["faces"], hd["v_template"]
    vl = W.argmax(1)
    l0, l1, l2 = vl[F[:, 0]], vl[F[:, 1]], vl[F[:, 2]]
    fl = np.where((l0 == l1) | (l0 == l2), l0, np.where(l1 == l2, l1, np.minimum(np.minimum(l0, l1), l2)))
    children = {k: [c for c in range(16) if MANO_PARENTS[c] == k] for k in range(16)}
    tight, ext, verts = [], [], []
    for k in range(16):
        tf = F[fl == k]
        tight.append(tf)
        tree = cKDTree(V[np.unique(tf)])
        group = [k] + ([MANO_PARENTS[k]] if MANO_PARENTS[k] >= 0 else []) + children[k]
        cand = F[np.isin(fl, group)]
        d, _ = tree.query(V[cand.reshape(-1)])
        ext.append(cand[(d.reshape(-1, 3) <= extended_dist).all(1)])
        verts.append(np.nonzero(vl == k)[0])
    def pad(lst, w):
        n = max(len(x) for x in lst)
        out = -np.ones((16, n, 3), np.int32) if w == 3 else np.zeros((16, n), np.int64)
        for k, x in enumerate(lst):
            if w == 3:
                out[k, :len(x)] = x
            else:
                out[k, :] = x[0]
                out[k, :len(x)] = x
        return out
    return {"tight_face_tensor": pad(tight, 3), "extended_face_tensor": pad(ext, 3), "tight_vert_selector": pad(verts, 1),
            "parents": np.array(MANO_PARENTS, np.int64), "joint_mapper": np.ones(16, np.bool_)}


def anchors(hd, n, rng):
    V, F = hd["v_template"], hd["faces"]
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1) / 2
    idx = rng.choice(len(F), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    su = np.sqrt(u)
    w0, w1, w2 = 1 - su, su * (1 - v), su * v
    pts = w0[:, None] * a[idx] + w1[:, None] * b[idx] + w2[:, None] * c[idx]
    j4 = (hd["J_regressor"] @ V)[4]
    return {"sample_face_tensor": F[idx].astype(np.int64), "w0": w0[None].astype(np.float32), "w1": w1[None].astype(np.float32),
            "w2": w2[None].astype(np.float32), "sample_points": (pts - j4).astype(np.float32)}
