"""The synthesiser's 20 finger parameters (per long finger: MCP flexion and spread, PIP and DIP flexion; thumb: CMC
flexion and opposition, MCP and IP flexion), their joint limits, their linear map to the 45 MANO axis-angle numbers
(axes from the hand model's own rest joints, so the same code serves the stand-in and the licensed MANO) and which
of them move each link."""

from __future__ import annotations

import numpy as np
import torch

from service.core.bodies.hand_poses import FINGER_JOINTS
from service.core.vectors import unit

FINGERS = ("index", "middle", "pinky", "ring", "thumb")  # MANO order
LONG_FINGERS = ("index", "middle", "ring", "pinky")


# parameter layout: 4 per long finger (mcp flex, mcp spread, pip flex, dip flex), then 4 for the thumb
# (cmc flex, cmc opposition, mcp flex, ip flex)
PARAM_NAMES = tuple([f"{f}_{k}" for f in LONG_FINGERS for k in ("mcp", "spread", "pip", "dip")]
                    + ["thumb_cmc", "thumb_opp", "thumb_mcp", "thumb_ip"])
N_PARAMS = len(PARAM_NAMES)
_LONG_LIMITS = {"mcp": (-0.25, 1.6), "spread": (-0.3, 0.3), "pip": (0.0, 1.9), "dip": (0.0, 1.3)}
_THUMB_LIMITS = {"thumb_cmc": (-0.5, 0.6), "thumb_opp": (-0.3, 1.4), "thumb_mcp": (-0.4, 0.8),
                 "thumb_ip": (-0.3, 1.2)}


def _limits() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) [20] limits of the finger parameters."""
    lo, hi = [], []
    for name in PARAM_NAMES:
        a, b = _THUMB_LIMITS[name] if name.startswith("thumb") else _LONG_LIMITS[name.split("_")[1]]
        lo.append(a)
        hi.append(b)
    return np.array(lo), np.array(hi)


PARAM_LO, PARAM_HI = _limits()


class FingerModel:
    """Finger parameters [B, 20] → MANO hand pose [B, 45] (axis-angle), linear, axes from the rest joints.

    Long fingers flex about (bone direction × palm normal), towards the palm, and spread about the palm normal; the
    thumb's joints flex about (bone direction × direction to the palm centre) and its CMC also turns about the
    hand's long axis, under the palm (opposition)."""

    def __init__(self, rest_joints: np.ndarray, palm_normal: np.ndarray):
        j = np.asarray(rest_joints, dtype=np.float64)[:16]
        n = unit(np.asarray(palm_normal, dtype=np.float64))
        a = np.zeros((45, N_PARAMS))

        def put(joint: int, param: int, axis: np.ndarray) -> None:
            a[(joint - 1) * 3:(joint - 1) * 3 + 3, param] = unit(axis)

        def bone(joint: int, k: int, ids: tuple[int, int, int]) -> np.ndarray:
            child = j[ids[k + 1]] if k < 2 else j[joint] + (j[joint] - j[ids[k - 1]])
            return unit(child - j[joint])

        for fi, f in enumerate(LONG_FINGERS):
            ids = FINGER_JOINTS[f]
            for k, joint in enumerate(ids):
                d = bone(joint, k, ids)
                col = fi * 4 + (0 if k == 0 else k + 1)
                put(joint, col, np.cross(d, n))
            put(ids[0], fi * 4 + 1, n)
        ids = FINGER_JOINTS["thumb"]
        centre = j[[0, 1, 4, 7, 10]].mean(0) + 0.025 * n
        hand_axis = unit(j[4] - j[0])
        for k, joint in enumerate(ids):
            d = bone(joint, k, ids)
            q = centre - j[joint]
            q = q - (q @ d) * d
            put(joint, 16 + (0 if k == 0 else k + 1), np.cross(d, q))
        d13 = bone(13, 0, ids)
        opp = hand_axis if (np.cross(hand_axis, d13) @ n) > 0 else -hand_axis  # turns the thumb palm-wards
        put(13, 17, opp)
        self.matrix = torch.as_tensor(a, dtype=torch.float32)  # [45, P]
        self.lo = torch.as_tensor(PARAM_LO, dtype=torch.float32)
        self.hi = torch.as_tensor(PARAM_HI, dtype=torch.float32)

    def pose(self, params: torch.Tensor) -> torch.Tensor:
        """Finger parameters [B,20] → MANO hand pose [B,45]."""
        return params @ self.matrix.T

    def clamp(self, params: torch.Tensor) -> torch.Tensor:
        """Parameters projected into the joint-limit box."""
        return torch.maximum(torch.minimum(params, self.hi), self.lo)


def link_parameters() -> dict[int, list[int]]:
    """Finger parameter columns that move each link (the link's own joint and the proximal joints of its finger)."""
    out: dict[int, list[int]] = {0: []}
    for fi, f in enumerate(LONG_FINGERS):
        ids = FINGER_JOINTS[f]
        cols = [[fi * 4, fi * 4 + 1], [fi * 4 + 2], [fi * 4 + 3]]
        for k, link in enumerate(ids):
            out[link] = [c for part in cols[:k + 1] for c in part]
    ids = FINGER_JOINTS["thumb"]
    cols = [[16, 17], [18], [19]]
    for k, link in enumerate(ids):
        out[link] = [c for part in cols[:k + 1] for c in part]
    return out
