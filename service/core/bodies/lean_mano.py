"""A lean MANO forward for zero betas: the few batched operations that refine and polish need at every step.

The ``smplx`` forward (and a joint-by-joint chain) costs hundreds of tiny tensor operations per call; at batch 1
the polish pays for each of them twice (forward and backward). This forward chains the kinematic tree one depth
level at a time (MANO: root, then five fingers × three levels, so three batched products) and skins in a single
matrix product, by writing linear-blend skinning as

    v'_i = Σ_k w_ik (G_k (v_i − J_k) + P_k) = Σ_{k,c} w_ik (v_i − J_k)_c · G_k[:, c] + Σ_k w_ik P_k

— linear in the joints' global affine transforms (G_k, P_k), with coefficients w_ik (v_i − J_k) that depend only on
the rest mesh and are precomputed. Pose blend shapes (zero for the stand-in hand) add Σ_k w_ik G_k Δv_i where an
asset has them. Same vertices as the ``smplx`` MANO forward to float round-off (tested).
"""

from __future__ import annotations

import torch

from service.core.rotations import axis_angle_to_matrix


def depth_levels(parents: list[int]) -> list[list[int]]:
    """Joints grouped by depth in the tree (root first, alone), each level ordered by its parents' order in the
    level above, so that a level's parents are a gather (or, for MANO, a plain slice) of the level above."""
    children: dict[int, list[int]] = {}
    for j, p in enumerate(parents[1:], start=1):
        children.setdefault(int(p), []).append(j)
    levels = [[0]]
    while True:
        nxt = [c for p in levels[-1] for c in children.get(p, [])]
        if not nxt:
            return levels
        levels.append(nxt)


class SkinnedHand(torch.nn.Module):
    """The MANO forward for zero betas, right-hand parameters in, vertices out: (go [B,3], hp [B,45], tr [B,3]) →
    [B,V,3]. ``model`` is an ``smplx`` MANO module (or anything with its buffers)."""

    def __init__(self, model) -> None:
        super().__init__()
        v = model.v_template.detach().float()
        j = model.J_regressor.detach().float() @ v  # [J,3] rest joints
        w = model.lbs_weights.detach().float()  # [V,J]
        parents = [int(p) for p in model.parents.detach().long().tolist()]
        levels = depth_levels(parents)
        order = [k for lvl in levels for k in lvl]
        if sorted(order) != list(range(len(parents))):
            raise ValueError("the kinematic tree has joints not reachable from the root")
        pos = {k: i for lvl in levels for i, k in enumerate(lvl)}
        self.register_buffer("order", torch.tensor(order, dtype=torch.long))
        # per level: its slice of ``order`` and the positions of its parents in the level above (None where a
        # slice or a broadcast of the level above gives them)
        self.slices: list[tuple[int, int]] = []
        self.gathers: list[torch.Tensor | None] = []
        start = 1
        for d in range(1, len(levels)):
            par = [pos[parents[k]] for k in levels[d]]
            aligned = len(levels[d - 1]) == 1 or par == list(range(len(levels[d - 1])))
            self.slices.append((start, start + len(par)))
            self.gathers.append(None if aligned else torch.tensor(par, dtype=torch.long))
            start += len(par)
        j_rel = j.clone()
        j_rel[1:] = j[1:] - j[parents[1:]]
        # bottom rows [J_rel, 1] of the transposed local transforms [[Rᵀ, 0], [J_rel, 1]], in level order
        self.register_buffer("bottom", torch.cat([j_rel, torch.ones(len(j), 1)], 1)[order][:, None])  # [J,1,4]
        # skinning coefficients: w_ik (v_i − J_k)_c for c < 3, w_ik for c = 3, joints in level order → [V, 4J]
        wo, jo = w[:, order], j[order]
        coef = torch.cat([wo[:, :, None] * (v[:, None, :] - jo[None]), wo[:, :, None]], 2)
        self.register_buffer("coef", coef.reshape(len(v), -1))
        posedirs = model.posedirs.detach().float()
        has_pd = bool(posedirs.abs().max() > 0)
        self.register_buffer("posedirs", posedirs if has_pd else torch.zeros(0))  # [9(J−1), 3V]
        self.register_buffer("w_ordered", wo if has_pd else torch.zeros(0))
        self.register_buffer("eye", torch.eye(3))
        self.n_joints = len(parents)

    def forward(self, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
        """Vertices [B,V,3] of the posed hand (axis-angle root and finger rotations, translation)."""
        b, nj = go.shape[0], self.n_joints
        rot = axis_angle_to_matrix(torch.cat([go, hp], 1).reshape(b, nj, 3))  # [B,J,3,3], joint order
        rot_t = rot[:, self.order].transpose(2, 3)  # level order, transposed
        local_t = torch.cat([torch.nn.functional.pad(rot_t, (0, 1)), self.bottom.expand(b, -1, -1, -1)], 2)
        glob = [local_t[:, :1, :, :3]]  # [B,n,4,3]: transposed global affine transforms [[G_kᵀ], [P_k]]
        for (s, e), gather in zip(self.slices, self.gathers, strict=True):
            parent = glob[-1] if gather is None else glob[-1][:, gather]
            glob.append(local_t[:, s:e] @ parent)
        g = torch.cat(glob, 1)  # [B,J,4,3]
        out = self.coef @ g.reshape(b, 4 * nj, 3)
        if self.posedirs.numel():
            feat = (rot[:, 1:] - self.eye).reshape(b, -1)
            dv = (feat @ self.posedirs).reshape(b, -1, 3)  # pose corrective of each vertex
            blend = (self.w_ordered @ g[:, :, :3].reshape(b, nj, 9)).reshape(b, -1, 3, 3)  # Σ_k w_ik G_kᵀ
            out = out + (dv[..., None] * blend).sum(2)
        return out + tr[:, None]
