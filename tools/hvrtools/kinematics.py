"""The hand's kinematics, once for every tool: axis-angles to rotations, the kinematic chain's world
transforms and linear blend skinning (MANO's formulation, Romero et al. 2017). Batched over any leading
dimensions, in the dtype of the inputs (the MANO layer and the synthetic video use float64, the
HandAvatar model float32)."""
import torch


def rodrigues(rv, reference=False):
    """(B, 3) axis-angles -> (B, 3, 3) rotation matrices.

    reference=False: exact, the identity for a zero vector (smplx's convention).
    reference=True: the HandAvatar code's batch_rodrigues, which adds 1e-8 to every component before
    taking the norm (so a zero vector gives a rotation of ~1.7e-8 rad); the faithful model uses it."""
    angle = (rv + 1e-8 if reference else rv).norm(dim=1, keepdim=True)
    axis = rv / (angle if reference else angle.clamp_min(1e-30))
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=1).view(-1, 3, 3)
    s, c = torch.sin(angle)[:, :, None], torch.cos(angle)[:, :, None]
    eye = torch.eye(3, dtype=rv.dtype)[None]
    return eye + s * K + (1 - c) * (K @ K)


def world_transforms(R, J, parents):
    """The kinematic chain: local rotations R (..., K, 3, 3) about the rest joints J (..., K, 3), with
    parents[k] < k (parents[0] is the root) -> world transforms G (..., K, 4, 4),
    G_k = G_parent [R_k | J_k - J_parent]. G[..., :3, 3] are the posed joints."""
    parents = [int(p) for p in parents]
    rel = J.clone()
    rel[..., 1:, :] = J[..., 1:, :] - J[..., parents[1:], :]
    local = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype)
    local[..., :3, :3] = R
    local[..., :3, 3] = rel
    local[..., 3, 3] = 1
    G = [local[..., 0, :, :]]
    for k in range(1, R.shape[-3]):
        G.append(G[parents[k]] @ local[..., k, :, :])
    return torch.stack(G, dim=-3)


def skinning_transforms(G, J):
    """World transforms with the rest joints removed: A_k = G_k - [0 | G_k^R J_k] (..., K, 4, 4)."""
    A = G.clone()
    A[..., :3, 3] = G[..., :3, 3] - (G[..., :3, :3] @ J[..., :, :, None])[..., 0]
    return A


def blend(W, A, V):
    """Linear blend skinning: per-vertex weights W (N, K), skinning transforms A (..., K, 4, 4), rest
    vertices V (..., N, 3) -> posed vertices (..., N, 3)."""
    K = A.shape[-3]
    T = (W @ A.reshape(*A.shape[:-3], K, 16)).reshape(*A.shape[:-3], W.shape[0], 4, 4)
    return (T[..., :3, :3] @ V[..., None])[..., 0] + T[..., :3, 3]
