"""Hand translations through the arm: the shoulder, elbow and wrist turns that move the hand without turning it."""

from __future__ import annotations

import torch

from service.core.bodies.joints import ARM_CHAIN
from service.core.bodies.layout import full_pose
from service.core.bodies.subset import SubsetSmplx
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle, unwrap_axis_angle

ARM_DAMPING_M2 = 1e-4  # bounds the arm's turn to about 50 rad per metre of hand translation along a straight arm


def arm_translation(model: SubsetSmplx, params: dict[str, torch.Tensor], side: str) -> torch.Tensor:
    """Joint-frame steps [B, 3, 3, 3] of the ``side`` shoulder, elbow and wrist per metre of hand translation
    (step_k = map[:, k] @ t): the least-norm shoulder and elbow turns ω that move the wrist by t, and the wrist
    turned back by −Σω so that the hand does not turn (all to first order; shorter along a nearly straight arm)."""
    _, sh, el, wr = ARM_CHAIN[side]
    b = model.batch
    dtype = model.shaped.dtype
    g_rot, joints = model.tree.chain(axis_angle_to_matrix(full_pose(params, b, dtype)), model.rest_joints)
    a = torch.cat([-_skew(joints[:, wr] - joints[:, sh]), -_skew(joints[:, wr] - joints[:, el])], -1)  # [B, 3, 6]
    # [B, 6, 3]: world ω per unit t, damped where the arm is nearly straight (no turn moves the wrist along it)
    w = a.transpose(1, 2) @ torch.linalg.inv(a @ a.transpose(1, 2) + ARM_DAMPING_M2 * torch.eye(3, dtype=dtype))
    worlds = torch.stack([w[:, :3], w[:, 3:], -(w[:, :3] + w[:, 3:])], 1)  # [B, 3 joints, 3, 3]
    return g_rot[:, [sh, el, wr]].transpose(-1, -2) @ worlds  # δ_k = R_kᵀ ω_k


def translate_hand(params: dict[str, torch.Tensor], side: str, arm: torch.Tensor, t: torch.Tensor
                   ) -> dict[str, torch.Tensor]:
    """``params`` with the arm turned by the steps of :func:`arm_translation` (``arm``) for hand translations
    t [B, 3] (m)."""
    steps = torch.einsum("bkij,bj->bki", arm, t.to(arm.dtype)).to(params["body_pose"].dtype)
    bp = params["body_pose"].reshape(-1, 21, 3).clone()
    for i, j in enumerate(ARM_CHAIN[side][1:]):
        old = bp[:, j - 1]
        turned = matrix_to_axis_angle(axis_angle_to_matrix(old) @ axis_angle_to_matrix(steps[:, i]))
        bp[:, j - 1] = unwrap_axis_angle(turned, old)
    return {**params, "body_pose": bp.reshape(-1, 63)}


def _skew(x: torch.Tensor) -> torch.Tensor:
    """[..., 3] → the cross-product matrices [..., 3, 3] (skew(x)·y = x × y)."""
    z = torch.zeros_like(x[..., 0])
    return torch.stack([torch.stack([z, -x[..., 2], x[..., 1]], -1), torch.stack([x[..., 2], z, -x[..., 0]], -1),
                        torch.stack([-x[..., 1], x[..., 0], z], -1)], -2)
