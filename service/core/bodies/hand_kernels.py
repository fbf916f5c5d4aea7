"""MANO's rest geometry as the compiled skinning kernels (:mod:`service.core.bodies.skinning_kernels`) take it, for
the grasp searches and steps that pose one hand at a time: the same linear-blend skinning as
:class:`~service.core.bodies.lean_mano.SkinnedHand` (pose blend shapes included where an asset has them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core.bodies.lean_mano import SkinnedHand
from service.core.bodies.skinning_kernels import blend_rows, check_parents, sparse_weights
from service.core.cache import once_per


@dataclass(frozen=True)
class CompiledHand:
    """A hand's rest geometry as the kernels take it: rest vertices [V,3] and joints [J,3], parents [J], skinning
    weights as per-vertex lists of (joint, weight) ([V,W] each, padded with weight 0) and pose blend shapes per
    vertex ([V, 3, 9(J−1)]; [0, 3, 0] without them)."""

    rest_vertices: np.ndarray
    rest_joints: np.ndarray
    parents: np.ndarray
    weight_joints: np.ndarray
    weights: np.ndarray
    pose_dirs: np.ndarray

    def arrays(self) -> tuple:
        """The fields in the kernels' argument order."""
        return (self.rest_vertices, self.rest_joints, self.parents, self.weight_joints, self.weights, self.pose_dirs)


def compiled_hand(hand: SkinnedHand) -> CompiledHand:
    """The :class:`CompiledHand` of ``hand``, built once per hand."""

    def build() -> CompiledHand:
        wj, w = sparse_weights(hand.lbs_weights)
        return CompiledHand(
            rest_vertices=hand.rest_vertices, rest_joints=hand.rest_joints, parents=check_parents(hand.parents),
            weight_joints=wj, weights=w, pose_dirs=blend_rows(hand.pose_dirs))

    return once_per(hand, "compiled-hand", build)
