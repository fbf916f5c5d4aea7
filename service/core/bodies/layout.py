"""The SMPL-X and MANO parameter layout (DESIGN §3): which parameters there are, their sizes, and how the pose
parameters make up the 55-joint full pose (global orient, body, jaw, eyes, left hand, right hand)."""

from __future__ import annotations

from collections.abc import Mapping

import torch

# pose parameters in full-pose order, with the number of joints each covers
SMPLX_POSE_PARTS: tuple[tuple[str, int], ...] = (
    ("global_orient", 1), ("body_pose", 21), ("jaw_pose", 1), ("leye_pose", 1), ("reye_pose", 1),
    ("left_hand_pose", 15), ("right_hand_pose", 15),
)
SMPLX_POSE_KEYS: tuple[str, ...] = tuple(name for name, _ in SMPLX_POSE_PARTS)
# each pose parameter's joints as a slice of the full pose's 55 joints
SMPLX_POSE_SLICES: dict[str, slice] = {}
_start = 0
for _name, _n in SMPLX_POSE_PARTS:
    SMPLX_POSE_SLICES[_name] = slice(_start, _start + _n)
    _start += _n
# every SMPL-X parameter with its width (axis-angle: 3 per joint)
SMPLX_PARAMS: dict[str, int] = {
    "betas": 10, "global_orient": 3, "body_pose": 63, "left_hand_pose": 45, "right_hand_pose": 45,
    "jaw_pose": 3, "leye_pose": 3, "reye_pose": 3, "expression": 10, "transl": 3,
}
MANO_PARAMS: dict[str, int] = {"betas": 10, "global_orient": 3, "hand_pose": 45, "transl": 3}


def full_pose(params: Mapping[str, torch.Tensor], batch: int, dtype: torch.dtype) -> torch.Tensor:
    """The axis-angle full pose [B, 55, 3] of SMPL-X pose parameters (missing ones are zero)."""
    parts = []
    for key, n in SMPLX_POSE_PARTS:
        v = params.get(key)
        parts.append(torch.zeros(batch, n, 3, dtype=dtype) if v is None else v.reshape(batch, n, 3).to(dtype))
    return torch.cat(parts, 1)


def split_full_pose(aa: torch.Tensor) -> dict[str, torch.Tensor]:
    """A full pose [B, 55, 3] (or [B, 165]) → SMPL-X pose parameters (global_orient [B, 3], body_pose [B, 63], …)."""
    b = aa.shape[0]
    aa = aa.reshape(b, -1, 3)
    return {name: aa[:, sl].reshape(b, -1) for name, sl in SMPLX_POSE_SLICES.items()}
