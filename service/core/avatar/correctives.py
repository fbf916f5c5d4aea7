"""SMPL-X pose correctives baked into glTF morph targets.

A glTF skin has no pose blend shapes, but morph targets are applied before skinning, which is where SMPL-X adds its
correctives. The correctives of the clip's keyframes ([K, V, 3] offsets, from ``posedirs``) are written as a few
morph targets whose animated weights reproduce them at every keyframe: the first target is the grasp's own
offsets (weight 1 on the last frame, so the returned pose is exact), the others the leading singular vectors of
what the first leaves over in the other keyframes, as many as it takes to bring every keyframe within
``tolerance_m``. An asset without correctives (the stand-in body) gets none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core.avatar.rig import Rig, corrective_offsets

TOLERANCE_M = 1e-5  # 0.01 mm at every vertex of every keyframe
MAX_TARGETS = 16


@dataclass
class MorphTargets:
    names: list[str]
    targets: np.ndarray  # [r, V, 3] offsets in the body's z-up frame
    weights: np.ndarray  # [K, r] per keyframe
    max_error_m: float  # the largest vertex error left at any keyframe

    @staticmethod
    def none(keyframes: int) -> MorphTargets:
        return MorphTargets([], np.zeros((0, 0, 3)), np.zeros((keyframes, 0)), 0.0)


def pose_corrective_targets(rig: Rig, rotations: np.ndarray, tolerance_m: float = TOLERANCE_M,
                            max_targets: int = MAX_TARGETS) -> MorphTargets:
    """Morph targets and per-keyframe weights for the correctives of ``rotations`` [K, J, 3, 3] (last = grasp)."""
    k = len(rotations)
    offsets = corrective_offsets(rig, rotations)  # [K, V, 3]
    if rig.posedirs is None or not np.any(offsets):
        return MorphTargets.none(k)
    flat = offsets.reshape(k, -1)
    basis = [flat[-1]]
    rest = flat - np.outer(flat @ flat[-1] / max(flat[-1] @ flat[-1], 1e-30), flat[-1])
    if len(rest) > 1:
        _, s, vt = np.linalg.svd(rest[:-1], full_matrices=False)
        basis += [vt[i] for i in range(len(s)) if s[i] > 0]
    for r in range(1, min(len(basis), max_targets) + 1):
        b = np.asarray(basis[:r])
        weights = np.linalg.lstsq(b.T, flat.T, rcond=None)[0].T  # [K, r]
        weights[-1] = 0.0
        weights[-1, 0] = 1.0
        err = np.linalg.norm((weights @ b - flat).reshape(k, -1, 3), axis=2).max()
        if err <= tolerance_m:
            break
    return MorphTargets([f"pose_corrective_{i}" for i in range(r)], b.reshape(r, -1, 3), weights, float(err))
