"""Batched SMPL-X forward kinematics and linear-blend skinning of a vertex subset, from local rotation matrices.

The ``smplx`` library poses all 10k+ vertices and adds pose correctives; training CReach and correcting its samples
only need the 55 joints and a few hundred vertices, with gradients, for a batch of bodies of mixed gender. This
module does exactly that from the arrays of SMPL-X models (one per gender, same topology): joints are the rest
joints of the shaped body carried through the kinematic tree (identical to ``smplx``'s posed joints), vertices are
skinned with the model's weights. Pose correctives (``posedirs``) are left out: they are zero for the stand-in body,
so the subset is exact there, and a small approximation for the official one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

NUM_JOINTS = 55


def _levels(parents: np.ndarray) -> list[np.ndarray]:
    """Joints grouped by depth in the kinematic tree (root first), so each level is one batched product."""
    depth = np.zeros(len(parents), dtype=int)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    return [np.nonzero(depth == d)[0] for d in range(1, depth.max() + 1)]


class SubsetSkinner(torch.nn.Module):
    """FK + LBS of ``vertex_ids`` for SMPL-X models of several genders sharing one topology.

    ``models`` are ``smplx`` SMPL-X modules (or anything with their ``v_template``, ``shapedirs``, ``J_regressor``,
    ``lbs_weights`` and ``parents`` buffers); a sample's ``gender`` index picks one of them.
    """

    def __init__(self, models: Sequence[torch.nn.Module], vertex_ids: np.ndarray, num_betas: int = 10) -> None:
        super().__init__()
        ids = torch.as_tensor(np.asarray(vertex_ids), dtype=torch.long)
        vt, sd, jt, jsd = [], [], [], []
        for m in models:
            v_template = m.v_template.detach().double()
            shapedirs = m.shapedirs[..., :num_betas].detach().double()
            jreg = m.J_regressor.detach().double()
            vt.append(v_template[ids])
            sd.append(shapedirs[ids])
            jt.append(jreg @ v_template)
            jsd.append(torch.einsum("jv,vcb->jcb", jreg, shapedirs))
        self.register_buffer("v_template", torch.stack(vt).float())  # [G,S,3]
        self.register_buffer("shapedirs", torch.stack(sd).float())  # [G,S,3,B]
        self.register_buffer("j_template", torch.stack(jt).float())  # [G,55,3]
        self.register_buffer("j_shapedirs", torch.stack(jsd).float())  # [G,55,3,B]
        self.register_buffer("weights", models[0].lbs_weights.detach()[ids].float())  # [S,55]
        parents = models[0].parents.detach().cpu().numpy().astype(np.int64).copy()
        parents[0] = -1
        self.parents = parents
        self.levels = _levels(parents)
        self.vertex_ids = ids.numpy()

    def rest_joints(self, betas: torch.Tensor, gender: torch.Tensor) -> torch.Tensor:
        """Joints of the shaped, unposed bodies [B,55,3]."""
        return self.j_template[gender] + torch.einsum("bjck,bk->bjc", self.j_shapedirs[gender], betas)

    def fk(self, rotmats: torch.Tensor, betas: torch.Tensor, gender: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Forward kinematics without translation: (global rotations [B,55,3,3], joint positions [B,55,3],
        rest joints [B,55,3])."""
        rest = self.rest_joints(betas, gender)
        rel = rest.clone()
        par = torch.as_tensor(self.parents[1:])
        rel[:, 1:] = rest[:, 1:] - rest[:, par]
        rot_all = torch.empty_like(rotmats)
        pos_all = torch.empty_like(rest)
        rot_all[:, 0] = rotmats[:, 0]
        pos_all[:, 0] = rest[:, 0]
        for lvl in self.levels:
            p = torch.as_tensor(self.parents[lvl])
            lv = torch.as_tensor(lvl)
            pr = rot_all[:, p]
            rot_all[:, lv] = pr @ rotmats[:, lv]
            pos_all[:, lv] = pos_all[:, p] + (pr @ rel[:, lv, :, None])[..., 0]
        return rot_all, pos_all, rest

    def forward(self, rotmats: torch.Tensor, betas: torch.Tensor, gender: torch.Tensor,
                transl: torch.Tensor | None = None, vertices: bool = True
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Local rotations [B,55,3,3] (fullpose order), betas [B,nb], gender indices [B] → (joints [B,55,3],
        subset vertices [B,S,3] or None), both plus ``transl``."""
        rot_all, pos_all, rest = self.fk(rotmats, betas, gender)
        joints = pos_all
        verts = self.skin(rot_all, pos_all, rest, betas, gender) if vertices else None
        if transl is not None:
            joints = joints + transl[:, None]
            verts = verts + transl[:, None] if verts is not None else None
        return joints, verts

    def rest_vertices(self, betas: torch.Tensor, gender: torch.Tensor) -> torch.Tensor:
        """Subset vertices of the shaped, unposed bodies [B,S,3]."""
        g, bsz = self.shapedirs.shape[0], len(betas)
        shaped = betas @ self.shapedirs.reshape(g, -1, betas.shape[1]).transpose(1, 2)  # [G,B,S*3]
        return self.v_template[gender] + shaped[gender, torch.arange(bsz)].reshape(bsz, -1, 3)

    def skin(self, rot_all: torch.Tensor, pos_all: torch.Tensor, rest: torch.Tensor, betas: torch.Tensor,
             gender: torch.Tensor, axes: slice = slice(0, 3)) -> torch.Tensor:
        """Linear-blend skinning of the subset from :meth:`fk`'s output → [B,S,3] (or only the coordinates in
        ``axes``, e.g. ``slice(2, 3)`` for heights: a third of the work)."""
        bsz = rot_all.shape[0]
        rows = rot_all[:, :, axes]  # [B,55,a,3]
        na = rows.shape[2]
        offs = (pos_all - (rot_all @ rest[..., None])[..., 0])[..., axes]  # A_j: x -> R_j (x - J_j) + P_j
        per_joint = torch.cat([rows.reshape(bsz, NUM_JOINTS, na * 3), offs], dim=2)  # [B,55,4a]
        blend = self.weights @ per_joint.transpose(0, 1).reshape(NUM_JOINTS, -1)  # [S, B*4a]
        blend = blend.reshape(-1, bsz, na * 4).transpose(0, 1)  # [B,S,4a]
        v_rest = self.rest_vertices(betas, gender)
        return (blend[..., :na * 3].reshape(bsz, -1, na, 3) * v_rest[:, :, None]).sum(-1) + blend[..., na * 3:]
