"""Batched SMPL-X forward kinematics and linear-blend skinning of a vertex subset, from local rotation matrices.

The ``smplx`` library poses all 10k+ vertices and adds pose correctives; training CReach and correcting its samples
only need the 55 joints and a few hundred vertices, with gradients, for a batch of bodies of mixed gender. This
module does exactly that from the arrays of SMPL-X models (one per gender, same topology): joints are the rest
joints of the shaped body carried through the kinematic tree (identical to ``smplx``'s posed joints), vertices are
skinned with the model's weights. Pose correctives (``posedirs``) are left out: they are zero for the stand-in body,
so the subset is exact there, and a small approximation for the official one.

:class:`KinematicTree` (the chain) and :func:`blend_skin` are the core that
:class:`~service.core.bodies.subset.SubsetSmplx` (the whole-body optimiser's fixed-shape poser) shares.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
import torch

NUM_JOINTS = 55


def _doubling_tables(parents: Sequence[int]) -> list[torch.Tensor]:
    """Ancestor tables for pointer doubling over the kinematic tree plus an identity slot (index J): table k maps
    each slot to its 2^k-th ancestor (J once past the root); as many tables as the tree is deep, in bits."""
    n = len(parents)
    anc = [n if p < 0 else int(p) for p in list(parents)] + [n]
    depth = [0] * n
    for j in range(1, n):
        depth[j] = depth[anc[j]] + 1
    tables = []
    for _ in range(max(depth).bit_length() + 1):
        tables.append(torch.tensor(anc, dtype=torch.long))
        anc = [anc[a] for a in anc]
    return tables


@functools.lru_cache(maxsize=8)
def _homogeneous(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The constant bottom row [1,1,1,4] and identity [1,1,4,4] of homogeneous transforms (built once, not per
    call: the whole-body optimiser chains every iteration)."""
    return (torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype, device=device).reshape(1, 1, 1, 4),
            torch.eye(4, dtype=dtype, device=device)[None, None])


def depth_levels(parents: Sequence[int]) -> list[list[int]]:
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


def subtrees(parents: Sequence[int]) -> list[np.ndarray]:
    """Each joint's subtree, itself included: the joints whose chain to the root passes through it."""
    n = len(parents)
    out = []
    for j in range(n):
        members = []
        for k in range(n):
            q = k
            while q > 0 and q != j:
                q = int(parents[q])
            if q == j:
                members.append(k)
        out.append(np.asarray(members, dtype=np.int64))
    return out


class KinematicTree:
    """The SMPL-X kinematic tree and its forward kinematics, shared by :class:`SubsetSkinner` and
    :class:`~service.core.bodies.subset.SubsetSmplx`.

    Small batches (the whole-body optimiser's, where the cost is the number of operations) are chained by pointer
    doubling: a few batched 4×4 products instead of one per tree level; larger ones (training), where the
    arithmetic dominates, level by level with 3×3 products.
    """

    doubling_max_batch = 12  # measured crossover on one CPU thread (forward + backward)

    def __init__(self, parents: Sequence[int]) -> None:
        parents = [int(p) for p in parents]
        parents[0] = -1
        self.parents = torch.tensor(parents, dtype=torch.long)
        self.tables = _doubling_tables(parents)
        self.levels = [(torch.as_tensor(lvl), self.parents[lvl]) for lvl in depth_levels(parents)[1:]]

    def rotations(self, rotmats: torch.Tensor) -> torch.Tensor:
        """Local rotations [B,J,3,3] → global rotations [B,J,3,3], level by level."""
        rot_all = torch.empty_like(rotmats)
        rot_all[:, 0] = rotmats[:, 0]
        for lv, p in self.levels:
            rot_all[:, lv] = rot_all[:, p] @ rotmats[:, lv]
        return rot_all

    def chain(self, rotmats: torch.Tensor, rest: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Local rotations [B,J,3,3] and rest joints [B,J,3] → (global rotations [B,J,3,3], joint positions
        [B,J,3])."""
        b, n = rotmats.shape[:2]
        rel = torch.cat([rest[:, :1], rest[:, 1:] - rest[:, self.parents[1:]]], 1)
        if b > self.doubling_max_batch:
            rot_all = torch.empty_like(rotmats)
            pos_all = torch.empty_like(rest)
            rot_all[:, 0] = rotmats[:, 0]
            pos_all[:, 0] = rest[:, 0]
            for lv, p in self.levels:
                pr = rot_all[:, p]
                rot_all[:, lv] = pr @ rotmats[:, lv]
                pos_all[:, lv] = pos_all[:, p] + (pr @ rel[:, lv, :, None])[..., 0]
            return rot_all, pos_all
        bottom, eye = _homogeneous(rotmats.dtype, rotmats.device)
        # homogeneous local transforms [B,J+1,4,4]; slot J is an identity that the root (and, after the
        # doubling steps, every joint) points to
        local = torch.cat([torch.cat([rotmats, rel[..., None]], 3), bottom.expand(b, n, 1, 4)], 2)
        g = torch.cat([local, eye.expand(b, 1, 4, 4)], 1)
        for anc in self.tables:  # after step k each joint is relative to its 2^k-th ancestor
            g = g[:, anc] @ g
        return g[:, :n, :3, :3], g[:, :n, :3, 3]


def blend_skin(weights: torch.Tensor, rot_all: torch.Tensor, pos_all: torch.Tensor, rest: torch.Tensor,
               v_rest: torch.Tensor, axes: slice = slice(0, 3)) -> torch.Tensor:
    """Linear-blend skinning of rest vertices [B,S,3] with weights [S,J] by :meth:`KinematicTree.chain`'s
    transforms → [B,S,a] (only the coordinates in ``axes``, e.g. ``slice(2, 3)`` for heights: a third of the
    work)."""
    bsz, nj = rot_all.shape[:2]
    full = axes == slice(0, 3)
    rows = rot_all if full else rot_all[:, :, axes]  # [B,J,a,3]
    na = rows.shape[2]
    offs = pos_all - (rot_all @ rest[..., None])[..., 0]  # A_j: x -> R_j (x - J_j) + P_j
    offs = offs if full else offs[..., axes]
    per_joint = torch.cat([rows.reshape(bsz, nj, na * 3), offs], dim=2)  # [B,J,4a]
    blend = weights @ per_joint  # [B,S,4a]
    return (blend[..., :na * 3].reshape(bsz, -1, na, 3) * v_rest[:, :, None]).sum(-1) + blend[..., na * 3:]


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
        self.tree = KinematicTree(parents.tolist())
        self.vertex_ids = ids.numpy()

    def rest_joints(self, betas: torch.Tensor, gender: torch.Tensor) -> torch.Tensor:
        """Joints of the shaped, unposed bodies [B,55,3]."""
        return self.j_template[gender] + torch.einsum("bjck,bk->bjc", self.j_shapedirs[gender], betas)

    def fk(self, rotmats: torch.Tensor, betas: torch.Tensor, gender: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Forward kinematics without translation: (global rotations [B,55,3,3], joint positions [B,55,3],
        rest joints [B,55,3])."""
        rest = self.rest_joints(betas, gender)
        rot_all, pos_all = self.tree.chain(rotmats, rest)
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
        return blend_skin(self.weights, rot_all, pos_all, rest, self.rest_vertices(betas, gender), axes)
