"""Accepted grasps: one record each, the per-object result, and the arrays a shard stores."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass
class GraspRecord:
    """One accepted grasp (right hand), in the frame of the object posed by (object_rotation, object_translation)."""

    global_orient: np.ndarray
    hand_pose: np.ndarray
    transl: np.ndarray
    betas: np.ndarray
    palm_direction: np.ndarray
    approach_direction: np.ndarray
    interaction: np.ndarray  # [99,3] hand vertex − nearest object surface point
    object_rotation: np.ndarray
    object_translation: np.ndarray
    shape: int
    max_penetration_m: float
    contact_fingers: np.ndarray  # [5] bool in FINGERS order
    contact_ratio: float
    fc_epsilon: float


@dataclass
class ObjectResult:
    """The accepted grasps of one object, how many candidates were tried, why the others were rejected."""

    grasps: list[GraspRecord]
    candidates: int
    rejected: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


SHARD_ARRAYS = ("global_orient", "hand_pose", "transl", "betas", "palm_direction", "approach_direction",
                "interaction", "object_rotation", "object_translation", "shape", "max_penetration_m",
                "contact_fingers", "contact_ratio", "fc_epsilon")


def stack_records(records: Sequence[GraspRecord]) -> dict[str, np.ndarray]:
    """Records as the arrays of a shard, :data:`SHARD_ARRAYS`."""
    out = {}
    for name in SHARD_ARRAYS:
        vals = [getattr(r, name) for r in records]
        dtype = {"shape": np.int16, "contact_fingers": bool}.get(name, np.float32)
        out[name] = np.asarray(vals, dtype=dtype)
    return out
