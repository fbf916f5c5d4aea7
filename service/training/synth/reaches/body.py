"""The solver's differentiable body: forward kinematics of the 22 body joints, skinning of the kit's vertex subset
and the lumped centre of mass, exact for the stand-in (its pose correctives are zero)."""

from __future__ import annotations

import numpy as np
import torch

from service.core.bodies.joints import NUM_SMPLX_JOINTS, SMPLX_PARENTS, WRIST
from service.core.bodies.kinematics import KinematicTree
from service.core.rotations import axis_angle_to_matrix
from service.training.synth.reaches.config import GENDERS, NUM_BODY
from service.training.synth.reaches.kit import ANCHORS, body_kit
from service.training.synth.reaches.starts import Batch

R_WRIST = WRIST["right"]


class SolverBody:
    """Forward kinematics of the 22 body joints (:class:`~service.core.bodies.kinematics.KinematicTree`) and skinning
    of a vertex subset and of the centre of mass.

    Finger (and jaw/eye) rotations are fixed per candidate, so every vertex is carried by the frames of the 22 body
    joints alone: the part of a vertex moved by fingers is pre-posed into its wrist's rest frame."""

    def __init__(self, batch: Batch, dtype: torch.dtype = torch.float32) -> None:
        n = len(batch.height)
        self.n = n
        full_tree = KinematicTree(SMPLX_PARENTS)
        sub_n = None
        rest_j = np.zeros((n, NUM_SMPLX_JOINTS, 3))
        pts = None  # [N, S, 3]
        delta = None  # finger displacement, per wrist, in the wrist's rest frame: [N, S, 2, 3]
        com_mu = np.zeros((n, NUM_BODY, 3))
        com_m = np.zeros((n, NUM_BODY))
        for g, gname in enumerate(GENDERS):
            idx = np.nonzero(batch.gender == g)[0]
            if not len(idx):
                continue
            kit = body_kit(gname)
            if sub_n is None:
                sub_n = len(kit.subset)
                pts = np.zeros((n, sub_n, 3))
                delta = np.zeros((n, sub_n, 2, 3))
                self.kit = kit
            betas = batch.betas[idx]
            J = kit.rest_joints(betas)
            rest_j[idx] = J
            ni = len(idx)
            v_need = kit.v_template[kit.need][None] + (betas @ kit.need_shapedirs.T).reshape(ni, -1, 3)
            # fingers: per-joint map of a rest point x -> Q (x - J) + P, the body at rest and the fingers posed
            full = np.zeros((ni, NUM_SMPLX_JOINTS, 3))
            full[:, 25:55] = batch.hand_pose[idx].reshape(-1, 30, 3)
            Q, P = (x.numpy() for x in full_tree.chain(torch.as_tensor(axis_angle_to_matrix(full)),
                                                        torch.as_tensor(J)))
            # the finger-moved part of each vertex, in its wrist's rest frame (left wrist 0, right wrist 1)
            disp = np.zeros((ni, len(kit.need), 2, 3))
            for j, (rows, wj) in kit.finger_rows.items():
                vr = v_need[:, rows]
                mapped = (vr - J[:, j:j + 1]) @ Q[:, j].transpose(0, 2, 1) + P[:, j:j + 1]
                disp[:, rows, int(ANCHORS[j] == R_WRIST)] += wj[None, :, None] * (mapped - vr)
            delta[idx] = disp[:, kit.need_subset]
            pts[idx] = v_need[:, kit.need_subset]
            # centre of mass: the interior grid points, carried like their nearest surface vertex
            nn = kit.need_nn
            ipos = (kit.interior[None] + (v_need[:, nn] - kit.v_template[kit.interior_nn][None])
                    + disp[:, nn].sum(2))
            iw = kit.anchor_weights[kit.interior_nn]
            mu = iw.T[None] @ ipos
            m = np.broadcast_to(iw.sum(0), (ni, NUM_BODY)).copy()
            com_mu[idx], com_m[idx] = mu, m
        kit = self.kit
        t = lambda x: torch.as_tensor(x, dtype=dtype)  # noqa: E731
        self.J = t(rest_j[:, :NUM_BODY])
        self.pts = t(pts)
        # only hand vertices carry a finger displacement
        self.hand_rows = torch.as_tensor(np.nonzero(np.abs(delta).max((0, 2, 3)) > 0)[0])
        self.delta = t(delta[:, self.hand_rows.numpy()])  # [N,H,2,3]
        self.W = t(kit.anchor_weights[kit.subset])  # [S,22]
        self.com_mu = t(com_mu)
        self.com_m = t(com_m)
        self.mass = self.com_m.sum(1)
        # exact minus lumped centre of mass, refreshed by the solver from full smplx meshes now and then
        self.com_offset = torch.zeros(n, 3, dtype=dtype)
        self.tree = KinematicTree(SMPLX_PARENTS[:NUM_BODY])

    def forward(self, go: torch.Tensor, bp: torch.Tensor, tr: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Joint frames (rotations [N,22,3,3], positions [N,22,3]), subset vertices [N,S,3], centre of mass [N,3]."""
        rot = axis_angle_to_matrix(torch.cat([go[:, None], bp], 1))  # [N,22,3,3]
        n = go.shape[0]
        R, T = self.tree.chain(rot, self.J)
        T = T + tr[:, None]
        tvec = T - (R * self.J[:, :, None, :]).sum(-1)  # x_posed = R x_rest + tvec
        # Linear-blend skinning as kinematics.blend_skin computes it, in a layout (the rows of [R^T; t] blended, three
        # products summed) that is faster for this batch (docs/decisions/reach-solver-body-kinematics.md);
        # blend_skin keeps its own arithmetic, which the whole-body stage's figures depend on.
        G = torch.cat([R.transpose(-1, -2), tvec[:, :, None]], 2).reshape(n, NUM_BODY, 12)
        M = torch.einsum("sa,nac->nsc", self.W, G).reshape(n, -1, 4, 3)
        p = self.pts
        verts = p[..., 0:1] * M[:, :, 0] + p[..., 1:2] * M[:, :, 1] + p[..., 2:3] * M[:, :, 2] + M[:, :, 3]
        if len(self.hand_rows):
            rw = R[:, [WRIST["left"], WRIST["right"]]]  # [N,2,3,3]
            dh = self.delta  # [N,H,2,3]
            moved = (rw[:, None] * dh[..., None, :]).sum(-1).sum(2)  # [N,H,3]
            verts = verts.index_add(1, self.hand_rows, moved)
        mu = self.com_mu
        com = ((R * mu[:, :, None, :]).sum(-1) + tvec * self.com_m[..., None]).sum(1) / self.mass[:, None]
        com = com + self.com_offset
        return R, T, verts, com
