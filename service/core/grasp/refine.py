"""RefineNet's iterations on generated grasps (research notes §1.5): the hand-to-object distances recomputed before
iterations 2 and 3, from a kd-tree over the 2048 object points instead of a dense [B, V, 2048] matrix (same values)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from service.core import rotations
from service.core.grasp.hand import HandSpec
from service.core.grasp.object import GraspObject
from service.core.nets.cgrasp import decode_hand_6d

if TYPE_CHECKING:
    from service.core.nets.refinenet import RefineNet


def refine_grasps(refinenet: RefineNet, hand: HandSpec, obj: GraspObject, side: str, go: torch.Tensor, hp: torch.Tensor,
                  tr: torch.Tensor, n_iters: int = 3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """RefineNet's forward (research notes §1.5) with kd-tree h2o distances: returns refined (go, hp, tr)."""
    n_in = refinenet.bn1.num_features
    if n_in != hand.n_vertices:
        raise ValueError(f"RefineNet expects {n_in} hand vertices, the hand asset has {hand.n_vertices}")
    b = len(go)
    rot = rotations.axis_angle_to_matrix(torch.cat([go, hp], 1).reshape(b, 16, 3))
    pose6d = rotations.matrix_to_cgrasp_6d(rot).reshape(b, 96)
    transl = tr
    with torch.no_grad():
        for i in range(n_iters):
            if i == 0:
                verts = hand.skinned(go, hp, tr)
            else:  # (skinned from the 6D's matrices: no axis-angle round trip)
                verts = hand.skinned.from_rotations(rotations.cgrasp_6d_to_matrix(pose6d.reshape(b, -1, 6)), transl)
            h2o = torch.as_tensor(obj.point_distance(verts.numpy(), side), dtype=verts.dtype)
            # (the network on its device; hand, distances and the rest of the pipeline on the CPU)
            dev = refinenet.bn1.weight.device
            pose6d, transl = (t.cpu() for t in refinenet.step(h2o.to(dev), pose6d.to(dev), transl.to(dev)))
        p = decode_hand_6d(pose6d, transl)
    return p.global_orient, p.hand_pose, p.transl
