"""Capsules around the body's torso, thighs and head, from its joint positions: the solver keeps the arms and legs
out of them, and the verification measures how deep the arms still go into the torso's."""

from __future__ import annotations

import torch

# torso capsules: the spine chain, plus a left and a right side column (hip level to below the armpit)
TORSO_RADII = (0.10, 0.10, 0.10, 0.085, 0.08, 0.08)


def capsule_depth(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """How deep each point lies inside each capsule a-b, 0 outside (points [N,P,3]; a, b [N,C,3]; radius [N,C])
    → [N,P,C]."""
    ab = b - a
    ap = points[:, :, None] - a[:, None]
    tpar = ((ap * ab[:, None]).sum(-1) / (ab * ab).sum(-1)[:, None].clamp_min(1e-9)).clamp(0, 1)
    d = (ap - tpar[..., None] * ab[:, None]).norm(dim=-1)
    return torch.relu(radius[:, None] - d)


def torso_capsules(T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """End points (a, b) [N,6,3] of the torso capsules of bodies with joint positions T [N,22,3]."""
    pel, s1, s2, s3, neck = T[:, 0], T[:, 3], T[:, 6], T[:, 9], T[:, 12]
    hl, hr, sl, sr = T[:, 1], T[:, 2], T[:, 16], T[:, 17]
    sidel_a = hl * 0.6 + pel * 0.4
    sider_a = hr * 0.6 + pel * 0.4
    sidel_b = sl * 0.35 + s3 * 0.65 + (s2 - s3) * 0.25
    sider_b = sr * 0.35 + s3 * 0.65 + (s2 - s3) * 0.25
    a = torch.stack([pel, s1, s2, s3 * 0.5 + s2 * 0.5, sidel_a, sider_a], 1)
    b = torch.stack([s1, s2, s3 * 0.5 + s2 * 0.5, s3 * 0.7 + neck * 0.3, sidel_b, sider_b], 1)
    return a, b
