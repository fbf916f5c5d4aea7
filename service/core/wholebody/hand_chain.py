"""The grasping hand's vertices as a function of its arm and finger joints, with their analytic Jacobian."""

from __future__ import annotations

import numpy as np
import torch

from service.core.bodies.joints import ARM_CHAIN, LEFT_HAND_JOINTS, RIGHT_HAND_JOINTS
from service.core.bodies.kinematics import subtrees
from service.core.bodies.layout import full_pose
from service.core.bodies.subset import SubsetSmplx
from service.core.rotations import axis_angle_to_matrix


def chain_theta(p: dict[str, torch.Tensor], side: str) -> torch.Tensor:
    """The rotations [N, 18, 3] of the joints a :class:`HandChain` moves, in its order (shoulder, elbow, wrist, then
    the 15 finger joints), from SMPL-X parameters ``p``."""
    n = p["transl"].shape[0]
    _, sh, el, wr = ARM_CHAIN[side]
    bp = p["body_pose"].reshape(n, 21, 3)
    return torch.cat([bp[:, [sh - 1, el - 1, wr - 1]], p[f"{side}_hand_pose"].reshape(n, 15, 3)], 1)


def with_chain_theta(p: dict[str, torch.Tensor], th: torch.Tensor, side: str) -> dict[str, torch.Tensor]:
    """``p`` with the :class:`HandChain` joints set to ``th`` [N, 18, 3] (see :func:`chain_theta`)."""
    n = th.shape[0]
    _, sh, el, wr = ARM_CHAIN[side]
    bp = p["body_pose"].reshape(n, 21, 3).clone()
    bp[:, [sh - 1, el - 1, wr - 1]] = th[:, :3]
    return {**p, "body_pose": bp.reshape(n, 63), f"{side}_hand_pose": th[:, 3:].reshape(n, 45)}


class HandChain:
    """The grasping hand's vertices as a function of the arm (shoulder, elbow, wrist) and finger rotations, with
    their analytic Jacobian: a rotation δ (axis-angle, in joint k's frame) applied after joint k's own rotation
    turns everything below k about the posed joint J_k by ω = R_k·δ (R_k the joint's world rotation), so a vertex
    moves by ω × (P_k(v) − W_k(v)·J_k), with W_k its skinning weight on k's subtree and P_k that part of its blend.
    For a direction u at the vertex, ∂(u·v)/∂δ = R_kᵀ((P_k − W_k·J_k) × u)."""

    def __init__(self, model: SubsetSmplx, side: str) -> None:
        self.model = model
        parents = model.parents.tolist()
        _, sh, el, wr = ARM_CHAIN[side]
        self.finger_joints = list(LEFT_HAND_JOINTS if side == "left" else RIGHT_HAND_JOINTS)
        self.joints = [sh, el, wr, *self.finger_joints]  # the optimised joints, in parameter order
        w = model.weights  # [H, 55]
        self.used = torch.as_tensor(np.flatnonzero(w.sum(0).detach().numpy() > 0), dtype=torch.long)
        self.w = w[:, self.used]  # [H, U]
        subtree = subtrees(parents)
        mask = torch.tensor([[float(j in subtree[k]) for j in self.used.tolist()] for k in self.joints],
                            dtype=w.dtype)  # [K, U]: joint j below (or at) joint k
        self.sub_w = torch.einsum("hu,ku->hku", self.w, mask)  # [H, K, U]
        self.sub_total = self.sub_w.sum(-1)  # [H, K]

    def pose(self, p: dict[str, torch.Tensor], side: str) -> dict[str, torch.Tensor]:
        m = self.model
        b = m.batch
        dtype = m.shaped.dtype
        rot = axis_angle_to_matrix(full_pose(p, b, dtype))
        g_rot, joints = m.tree.chain(rot, m.rest_joints)
        rest = m.shaped
        if m.has_posedirs:
            feat = (rot[:, 1:] - torch.eye(3, dtype=dtype)).reshape(b, -1)
            rest = rest + (feat @ m.posedirs).reshape(b, -1, 3)
        r_u = g_rot[:, self.used]  # [B, U, 3, 3]
        offs = joints[:, self.used] - (r_u @ m.rest_joints[:, self.used, :, None])[..., 0]
        moved = torch.einsum("buij,bhj->bhui", r_u, rest) + offs[:, None]  # [B, H, U, 3]
        v = torch.einsum("hu,bhui->bhi", self.w, moved)
        transl = p.get("transl")
        t = torch.zeros(b, 1, 3, dtype=dtype) if transl is None else transl.reshape(b, 1, 3)
        jk = joints[:, self.joints]
        part = torch.einsum("hku,bhui->bhki", self.sub_w, moved)  # P_k(v) [B, H, K, 3]
        q = part - self.sub_total[None, :, :, None] * jk[:, None]  # the lever of each vertex about each joint
        return {"vertices": v + t, "q": q, "g_rot": g_rot[:, self.joints]}

    def motion(self, state: dict[str, torch.Tensor], step: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """First-order motion [B, R, 3] (in mm) of the vertices ``rows`` for joint steps [B, K, 3]."""
        q = state["q"][:, rows]
        omega = torch.einsum("bkij,bkj->bki", state["g_rot"], step)
        return 1000.0 * torch.cross(omega[:, None].expand_as(q), q, dim=-1).sum(2)

    def jacobian(self, state: dict[str, torch.Tensor], u: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """∂(u·v)/∂δ [B, R, 3K] of the vertices ``rows`` for directions u [B, R, 3] there."""
        q = state["q"][:, rows]
        c = torch.cross(q, u[:, :, None].expand_as(q), dim=-1)
        jac = torch.einsum("bkji,bhkj->bhki", state["g_rot"], c)  # R_kᵀ c
        return jac.reshape(*jac.shape[:2], -1)
