"""The correction of CReach's bodies: the lowest vertex put on the floor, then damped Gauss–Newton steps on the
spine and the reaching arm that bring the wrist onto its target and the arm along its direction."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from service.core import rotations
from service.core.bodies.joints import ARM_CHAIN
from service.core.bodies.kinematics import SubsetSkinner
from service.core.least_squares import levenberg_marquardt

SPINE_JOINTS = (3, 6, 9)


@dataclass
class CorrectionConfig:
    """Levenberg-Marquardt on the spine and the reaching arm (see :func:`correct_reach`)."""

    steps: int = 12
    direction_weight: float = 0.5  # residual weight of the unit arm-direction error (1 deg ≈ 0.9 cm of wrist)
    spine_prior: float = 3e-3  # cost per rad² of turning a spine joint away from the network's pose
    arm_prior: float = 1e-4  # the same for the collar, shoulder and elbow
    damping: float = 1e-4  # initial Levenberg-Marquardt damping (x0.3 after a step that lowers the cost, x10 after
    # one that does not, which is then undone)
    max_step_rad: float = 0.5
    tolerance_m: float = 1e-3  # stop early once every wrist is this close and every arm within tolerance_deg
    tolerance_deg: float = 0.1


def _chain_fk(local: torch.Tensor, rel: torch.Tensor, root: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Global rotations [B,C,3,3] and positions [B,C,3] along one kinematic chain (root first) from its local
    rotations [B,C,3,3], the rest offsets of each joint from its parent [B,C,3] and the root position [B,3]."""
    g, p = [local[:, 0]], [root]
    for i in range(1, local.shape[1]):
        p.append(p[-1] + (g[-1] @ rel[:, i, :, None])[..., 0])
        g.append(g[-1] @ local[:, i])
    return torch.stack(g, 1), torch.stack(p, 1)


def _reach_residuals(local: torch.Tensor, rel: torch.Tensor, root: torch.Tensor, targets: torch.Tensor,
                     directions: torch.Tensor, direction_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Residuals [B,6] (wrist − target, weighted unit-direction error) and their Jacobian [B,6,18] in the local
    axis-angle increments of the chain's joints 1–6 (spine1–3, collar, shoulder, elbow); the chain ends with the
    elbow and the wrist."""
    g_rot, pos = _chain_fk(local, rel, root)
    w, e = pos[:, -1], pos[:, -2]
    arm = e - w
    length = arm.norm(dim=-1, keepdim=True)
    d = arm / length
    r = torch.cat([w - targets, direction_weight * (d - directions)], dim=1)
    axes = g_rot[:, 1:-1].transpose(-1, -2)  # [B,K,3 (axis i),3]: the world axis of the local e_i
    piv = pos[:, 1:-1, None]
    dw = torch.linalg.cross(axes, (w[:, None, None] - piv).expand_as(axes), dim=-1)
    de = torch.linalg.cross(axes, (e[:, None, None] - piv).expand_as(axes), dim=-1)
    proj = torch.eye(3, dtype=local.dtype) - d[:, :, None] * d[:, None, :]
    dd = torch.einsum("bij,bkaj->bkai", proj, de - dw) / length[:, None, None]
    jac = torch.cat([dw, direction_weight * dd], dim=-1).reshape(len(local), -1, 6).transpose(1, 2)
    return r, jac


def lowest_z(skin: SubsetSkinner, rot: torch.Tensor, betas: torch.Tensor, gender: torch.Tensor,
              transl: torch.Tensor) -> torch.Tensor:
    """Height of each body's lowest (skinned) vertex [B]."""
    g_rot, pos, rest = skin.fk(rot, betas, gender)
    return skin.skin(g_rot, pos, rest, betas, gender, slice(2, 3))[..., 0].min(1).values + transl[:, 2]


def correct_reach(skin: SubsetSkinner, rotmats: torch.Tensor, transl: torch.Tensor, betas: torch.Tensor,
                  targets: torch.Tensor, directions: torch.Tensor, hand: str,
                  cfg: CorrectionConfig | None = None) -> torch.Tensor:
    """Move the reaching wrist onto ``targets`` [B,3] and the arm along ``directions`` [B,3] (unit wrist→elbow) by
    Levenberg-Marquardt steps on the local rotations of spine1–3 and of the arm's collar, shoulder and elbow, held
    near the network's pose by a Tikhonov prior (stronger on the spine); returns the corrected local rotations
    [B,55,3,3]. World frame, batched, no autograd; a sample's cost never rises (rejected steps are undone).

    A local increment δ of joint k (R_k ← R_k·exp(δ)) turns everything below k about the world axis G_k·δ through
    the joint, so the Jacobian columns are (G_k e_i) × (x − p_k) for the wrist and elbow positions x. Only the
    chain pelvis → spine1–3 → collar → shoulder → elbow → wrist is posed.
    """
    cfg = cfg or CorrectionConfig()
    chain = torch.as_tensor((0, *SPINE_JOINTS, *ARM_CHAIN[hand]))  # ... collar, shoulder, elbow, wrist
    n = len(rotmats)
    rest = skin.rest_joints(betas, torch.zeros(n, dtype=torch.long))[:, chain]
    rel = torch.cat([torch.zeros_like(rest[:, :1]), rest[:, 1:] - rest[:, :-1]], dim=1)
    root = rest[:, 0] + transl
    prior = torch.tensor([cfg.spine_prior] * 3 * len(SPINE_JOINTS) + [cfg.arm_prior] * 3 * 3, dtype=rotmats.dtype)
    args = (rel, root, targets, directions, cfg.direction_weight)
    wrist_tol2 = cfg.tolerance_m ** 2
    dir_tol = cfg.direction_weight * 2 * math.sin(math.radians(cfg.tolerance_deg) / 2)  # chord of that angle

    def residuals(state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        return _reach_residuals(state[0], *args)

    def apply(state: tuple[torch.Tensor, ...], delta: torch.Tensor) -> tuple[torch.Tensor]:
        cand = state[0].clone()
        cand[:, 1:-1] = state[0][:, 1:-1] @ rotations.axis_angle_to_matrix(delta.reshape(n, -1, 3))
        return (cand,)

    def done(r: torch.Tensor) -> bool:
        return bool(((r[:, :3] ** 2).sum(1) < wrist_tol2).all() and (r[:, 3:].norm(dim=1) < dir_tol).all())

    (local,) = levenberg_marquardt(residuals, apply, (rotmats[:, chain].clone(),), prior, steps=cfg.steps,
                                   damping=cfg.damping, max_block=cfg.max_step_rad, done=done)
    out = rotmats.clone()
    out[:, chain] = local
    return out
