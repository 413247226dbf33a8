"""A MANO layer in PyTorch with smplx's conventions, for hvr's tests: hand_pose (45 axis-angles of joints
1..15, relative to the flat hand, or to hands_mean when flat_hand_mean is False), global_orient, betas,
and transl added to the layer's output. Written from the MANO formulation (Romero et al. 2017: shape and
pose blend shapes, joints regressed from the shaped template, linear blend skinning), float64."""
import torch

from .kinematics import blend, rodrigues, skinning_transforms, world_transforms


class ManoLayer(torch.nn.Module):
    def __init__(self, hand, flat_hand_mean=True):
        """hand: the tensors of an hvr hand file (v_template, shapedirs, posedirs (V, 3, 135), J_regressor,
        weights, parents, hands_mean)."""
        super().__init__()
        d = torch.float64
        t = lambda k: torch.as_tensor(hand[k], dtype=d)
        self.v_template, self.shapedirs, self.J_regressor, self.weights = t("v_template"), t("shapedirs"), t("J_regressor"), t("weights")
        self.posedirs = t("posedirs")  # (V, 3, 135)
        self.parents = [int(p) for p in hand["parents"]]
        self.hands_mean = t("hands_mean")
        self.flat_hand_mean = flat_hand_mean

    def forward(self, global_orient, hand_pose, betas=None, transl=None):
        B = hand_pose.shape[0]
        d = torch.float64
        hand_pose = hand_pose.to(d).reshape(B, 45)
        if not self.flat_hand_mean:
            hand_pose = hand_pose + self.hands_mean
        full = torch.cat([global_orient.to(d).reshape(B, 3), hand_pose], dim=1).reshape(B * 16, 3)
        nb = self.shapedirs.shape[2]
        betas = torch.zeros(B, nb, dtype=d) if betas is None else torch.nn.functional.pad(betas.to(d), (0, nb - betas.shape[1]))
        v_shaped = self.v_template + torch.einsum("vcb,nb->nvc", self.shapedirs, betas)
        J = torch.einsum("jv,nvc->njc", self.J_regressor, v_shaped)  # rest joints from the shaped template
        R = rodrigues(full).view(B, 16, 3, 3)
        feat = (R[:, 1:] - torch.eye(3, dtype=d)).reshape(B, 135)
        v_posed = v_shaped + torch.einsum("vck,nk->nvc", self.posedirs, feat)
        G = world_transforms(R, J, self.parents)  # (B, 16, 4, 4)
        joints = G[:, :, :3, 3]
        verts = blend(self.weights, skinning_transforms(G, J), v_posed)
        if transl is not None:
            verts = verts + transl.to(d)[:, None, :]
            joints = joints + transl.to(d)[:, None, :]
        return verts, joints
