"""CReach placement: from a world target and approach direction to CReach's canonical conditions, and from the
decoded canonical body back to world-frame SMPL-X parameters (research notes CReach §1.6).

Frames. World: z-up, floor z = 0 (DESIGN §3). CReach canonical: y-up, floor y = 0, the body facing +z, with
(x, y, z)_canonical = (x, z, −y)_world (matrix ``CANONICAL_FROM_WORLD``). Before that change of axes the problem
is turned about the vertical so that the approach's floor projection points along world +y; in the canonical
frame the arm direction's horizontal part then points along −z, back towards the body, which stands on the
approach side facing the target.

The network's translation is relative to the reaching wrist, so the canonical wrist target can be anywhere at the
right height: we use (0, h, 0). The way back is one rigid motion p_world = A·p_canonical + b with A = Rzᵀ·Mᵀ and
b putting (0, h, 0) onto the target; SMPL-X rotates about the pelvis rest joint J0, hence
global_orient ← A·R and transl ← A·(J0 + t) + b − J0. The reference does the same in two steps (axes, then the yaw
about the vertical through the object's origin); one composed motion is exact and simpler.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core.errors import CoreError

CANONICAL_FROM_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def yaw_to_plus_y(horizontal: np.ndarray) -> np.ndarray:
    """Rotations about world z taking each unit floor direction [N, 3] onto +y → [N, 3, 3]."""
    a = np.arctan2(horizontal[:, 0], horizontal[:, 1])
    c, s = np.cos(a), np.sin(a)
    r = np.zeros((len(a), 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = c, -s, s, c, 1.0
    return r


@dataclass
class CanonicalConditions:
    wrist_height: np.ndarray  # [N, 1] target height above the floor
    direction: np.ndarray  # [N, 3] wrist→elbow unit vector in the canonical frame
    yaw: np.ndarray  # [N, 3, 3] the world rotation about z applied before the change of axes


def canonical_conditions(targets: np.ndarray, approach: np.ndarray, *, field: str = "approach_direction",
                         min_horizontal: float = 1e-3) -> CanonicalConditions:
    """CReach conditions for world targets [N, 3] and approach (= arm) directions [N, 3] (normalised here)."""
    targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    approach = np.atleast_2d(np.asarray(approach, dtype=np.float64))
    approach = approach / np.linalg.norm(approach, axis=1, keepdims=True)
    horizontal = approach * [1.0, 1.0, 0.0]
    norm = np.linalg.norm(horizontal, axis=1)
    if (norm < min_horizontal).any():
        raise CoreError("an arm straight up or down has no facing direction; tilt the approach direction",
                        field=field, code="vertical_approach")
    yaw = yaw_to_plus_y(horizontal / norm[:, None])
    direction = np.einsum("ij,njk,nk->ni", CANONICAL_FROM_WORLD, yaw, approach)
    return CanonicalConditions(wrist_height=targets[:, 2:3], direction=direction, yaw=yaw)


def world_from_canonical(global_orient: np.ndarray, transl: np.ndarray, pelvis: np.ndarray, targets: np.ndarray,
                         yaw: np.ndarray, wrist_height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Move canonical SMPL-X roots (rotations [N, 3, 3], translations [N, 3] with the wrist target at (0, h, 0))
    into the world: returns world global-orient rotations [N, 3, 3] and translations [N, 3]."""
    a = np.einsum("nji,kj->nik", yaw, CANONICAL_FROM_WORLD)  # Rzᵀ·Mᵀ
    b = np.asarray(targets, dtype=np.float64) - np.concatenate(
        [np.zeros((len(targets), 2)), np.asarray(wrist_height).reshape(-1, 1)], axis=1)
    orient = a @ global_orient
    t = np.einsum("nij,nj->ni", a, pelvis + transl) + b - pelvis
    return orient, t
