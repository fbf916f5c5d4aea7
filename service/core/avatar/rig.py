"""A SMPL-X body as a skeleton an engine can pose: shaped rest mesh and joints, skinning weights cut to k
influences, pose correctives, and the reference skinning (SMPL-X's own formula) that the exports are checked with.

Frames: everything here is in the body's z-up world frame (metres) as the ``smplx`` library returns it; a pose is
the 55 local rotation matrices of the full pose plus the *root position*, the pelvis joint's world position
(rest pelvis + ``transl``), which is what a glTF root node's translation is.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from service.core.bodies.joints import NUM_SMPLX_JOINTS, SMPLX_JOINTS
from service.core.bodies.kinematics import KinematicTree
from service.core.bodies.layout import SMPLX_POSE_PARTS
from service.core.bodies.models import SmplxBody


@dataclass
class Rig:
    """One shaped SMPL-X body (betas and expression applied), unposed."""

    names: tuple[str, ...]  # joint names, SMPL-X order
    parents: np.ndarray  # [J] parent index, -1 for the root
    rest_joints: np.ndarray  # [J, 3]
    rest_vertices: np.ndarray  # [V, 3]
    faces: np.ndarray  # [F, 3]
    weights: np.ndarray  # [V, J] the asset's skinning weights (rows sum to 1)
    posedirs: np.ndarray | None  # [(J-1)*9, V*3] pose correctives; None where the asset has none (all zero)

    @property
    def offsets(self) -> np.ndarray:
        """Each joint's rest position relative to its parent (the root's: its rest position) [J, 3]."""
        out = self.rest_joints.copy()
        out[1:] -= self.rest_joints[self.parents[1:]]
        return out


@dataclass
class Pose:
    """Keyframes of a body: local rotations [K, J, 3, 3] and root positions [K, 3] (world)."""

    rotations: np.ndarray
    root: np.ndarray

    def __len__(self) -> int:
        return len(self.root)

    def frame(self, k: int) -> Pose:
        k = k % len(self)
        return Pose(self.rotations[k:k + 1], self.root[k:k + 1])

    @staticmethod
    def stack(poses: list[Pose]) -> Pose:
        return Pose(np.concatenate([p.rotations for p in poses]), np.concatenate([p.root for p in poses]))


def smplx_rig(body: SmplxBody, betas: ArrayLike | None = None, expression: ArrayLike | None = None) -> Rig:
    """The rig of ``body``'s asset shaped by ``betas`` (and ``expression``), from the ``smplx`` model's arrays."""
    m = body.model
    shape = np.zeros(m.shapedirs.shape[-1] + m.expr_dirs.shape[-1])
    if betas is not None:
        b = np.asarray(betas, dtype=np.float64).reshape(-1)
        shape[:len(b)] = b
    if expression is not None:
        e = np.asarray(expression, dtype=np.float64).reshape(-1)
        shape[m.shapedirs.shape[-1]:m.shapedirs.shape[-1] + len(e)] = e
    dirs = torch.cat([m.shapedirs, m.expr_dirs], -1).detach().double().cpu().numpy()
    v = m.v_template.detach().double().cpu().numpy() + dirs @ shape
    joints = m.J_regressor.detach().double().cpu().numpy() @ v
    posedirs = m.posedirs.detach().double().cpu().numpy() if bool(torch.any(m.posedirs != 0)) else None
    parents = m.parents.detach().cpu().numpy().astype(np.int64).copy()
    parents[0] = -1
    return Rig(names=SMPLX_JOINTS, parents=parents, rest_joints=joints, rest_vertices=v,
               faces=np.asarray(body.faces, dtype=np.int64),
               weights=m.lbs_weights.detach().double().cpu().numpy(),
               posedirs=posedirs)


def params_pose(rig: Rig, params: Mapping[str, ArrayLike]) -> Pose:
    """The one-frame pose of SMPL-X parameters (DESIGN §3: axis-angle, flat hand mean, ``transl``)."""
    aa = np.concatenate([np.asarray(params.get(k, np.zeros(3 * n)), dtype=np.float64).reshape(n, 3)
                         for k, n in SMPLX_POSE_PARTS])
    transl = np.asarray(params.get("transl", np.zeros(3)), dtype=np.float64).reshape(3)
    return Pose(Rotation.from_rotvec(aa).as_matrix()[None], (rig.rest_joints[0] + transl)[None])


def forward_kinematics(rig: Rig, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations [K, J, 3, 3] and world joint positions [K, J, 3] of each keyframe."""
    tree = KinematicTree(rig.parents.tolist())
    k = len(pose)
    rest = torch.as_tensor(np.broadcast_to(rig.rest_joints, (k, *rig.rest_joints.shape)).copy())
    rot, pos = tree.chain(torch.as_tensor(pose.rotations, dtype=torch.float64), rest)
    shift = pose.root - rig.rest_joints[0]
    return rot.numpy(), pos.numpy() + shift[:, None]


def corrective_offsets(rig: Rig, rotations: np.ndarray) -> np.ndarray:
    """SMPL-X pose correctives of each keyframe [K, V, 3]: ``posedirs`` applied to (R_j − I) of the non-root
    joints (zeros where the asset has none)."""
    k, v = len(rotations), len(rig.rest_vertices)
    if rig.posedirs is None:
        return np.zeros((k, v, 3))
    feature = (rotations[:, 1:] - np.eye(3)).reshape(k, -1)
    return (feature @ rig.posedirs).reshape(k, v, 3)


def skin(rig: Rig, pose: Pose, weights: np.ndarray | None = None, correctives: bool = True) -> np.ndarray:
    """World vertices [K, V, 3] of each keyframe by SMPL-X's formula: rest vertices plus pose correctives, linear
    blend skinned with ``weights`` (default the asset's) by the joints' transforms."""
    weights = rig.weights if weights is None else weights
    rot, pos = forward_kinematics(rig, pose)
    k, j = rot.shape[:2]
    v = rig.rest_vertices[None] + (corrective_offsets(rig, pose.rotations) if correctives else 0.0)
    offs = pos - np.einsum("kjab,jb->kja", rot, rig.rest_joints)  # joint j: x -> R_j x + (P_j - R_j J_j)
    per_joint = np.concatenate([rot, offs[..., None]], 3)  # [K, J, 3, 4]
    blended = (weights @ per_joint.transpose(1, 0, 2, 3).reshape(j, -1)).reshape(-1, k, 3, 4).transpose(1, 0, 2, 3)
    return (blended[..., :3] @ v[..., None])[..., 0] + blended[..., 3]


@dataclass
class Influences:
    """Skinning weights cut to the ``k`` largest per vertex and renormalised (glTF's JOINTS_n/WEIGHTS_n)."""

    joints: np.ndarray  # [V, k] joint indices (0 where the weight is 0)
    weights: np.ndarray  # [V, k] float32, each row summing to 1 in float32
    truncated: np.ndarray  # [V] bool: vertices that had more than k non-zero weights

    def dense(self, num_joints: int = NUM_SMPLX_JOINTS) -> np.ndarray:
        """The cut weights as a [V, J] matrix."""
        out = np.zeros((len(self.joints), num_joints))
        np.add.at(out, (np.arange(len(self.joints))[:, None], self.joints), self.weights.astype(np.float64))
        return out


def influences(weights: np.ndarray, k: int) -> Influences:
    """The ``k`` largest weights of each vertex (ties by joint index), renormalised so that they sum to 1."""
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, order, 1)
    w = np.where(w > 0, w, 0.0)
    w = w / w.sum(1, keepdims=True)
    w32 = w.astype(np.float32)
    # make the float32 row sums exact: the largest weight takes up the rounding of the others
    w32[:, 0] = np.float32(1.0) - w32[:, 1:].sum(1, dtype=np.float32)
    joints = np.where(w32 > 0, order, 0).astype(np.uint8)
    return Influences(joints, w32, (weights > 0).sum(1) > k)
