"""The reach animation of a whole-body grasp: from a neutral standing pose at the standing place to the returned pose.

Two phases, keyframed at ``fps``: the *reach* turns every joint (slerp, eased) from the standing pose to a
pre-grasp pose, the grasp posture with the grasping wrist backed off along the reaching direction and the fingers
open; the *approach* then brings the wrist in along that direction (the arm solved at each keyframe so the wrist
lies on the line, its orientation the grasp's) while the fingers close. Every frame but the last is raised or
lowered so the body's lowest vertex stays at the grasp's height (the feet on the floor); the last frame is the
returned pose exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from service.core.avatar.rig import Pose, Rig, forward_kinematics, skin
from service.core.bodies.joints import ARM_CHAIN, LEFT_HAND_JOINTS, RIGHT_HAND_JOINTS, SMPLX_JOINTS
from service.core.bodies.kinematics import KinematicTree
from service.core.rotations import axis_angle_to_matrix

ANKLES = (SMPLX_JOINTS.index("left_ankle"), SMPLX_JOINTS.index("right_ankle"))
SHOULDERS = {"left": SMPLX_JOINTS.index("left_shoulder"), "right": SMPLX_JOINTS.index("right_shoulder")}
ELBOWS = {"left": SMPLX_JOINTS.index("left_elbow"), "right": SMPLX_JOINTS.index("right_elbow")}
FINGERS = {"left": LEFT_HAND_JOINTS, "right": RIGHT_HAND_JOINTS}


@dataclass(frozen=True)
class ClipSpec:
    """Timing and shape of the clip."""

    fps: float = 8.0  # keyframes per second
    reach_s: float = 1.5  # standing → pre-grasp
    approach_s: float = 0.75  # pre-grasp → grasp, along the reaching direction
    approach_m: float = 0.12  # how far out along the reaching direction the approach starts
    arm_down_deg: float = 70.0  # the standing pose's arms, down from the T-pose
    elbow_bend_deg: float = 10.0


@dataclass
class Clip:
    """Keyframe times [K] (s) and the body's pose at each; the last keyframe is the grasp."""

    times: np.ndarray
    pose: Pose
    spec: ClipSpec

    @property
    def duration_s(self) -> float:
        return float(self.times[-1])


def _ease(s: np.ndarray) -> np.ndarray:
    return s * s * (3.0 - 2.0 * s)


def standing_pose(rig: Rig, grasp: Pose, spec: ClipSpec = ClipSpec()) -> Pose:
    """A neutral standing pose facing the grasp's way at its standing place: upright (the grasp's root turned by
    the shortest arc that brings its up axis to world up), arms down, other joints at rest, the feet's midpoint
    over the grasp's, the lowest vertex on the grasp's lowest height."""
    k = grasp.frame(-1)
    up = k.rotations[0, 0] @ np.array([0.0, 1.0, 0.0])  # SMPL-X's canonical frame is y-up
    axis = np.cross(up, [0.0, 0.0, 1.0])
    angle = np.arctan2(np.linalg.norm(axis), up[2])
    tilt = Rotation.from_rotvec(axis / max(np.linalg.norm(axis), 1e-12) * angle).as_matrix()
    rot = np.broadcast_to(np.eye(3), grasp.rotations.shape[1:]).copy()
    rot[0] = tilt @ k.rotations[0, 0]
    down = np.deg2rad(spec.arm_down_deg)
    bend = np.deg2rad(spec.elbow_bend_deg)
    rot[SHOULDERS["left"]] = Rotation.from_rotvec([0.0, 0.0, -down]).as_matrix()
    rot[SHOULDERS["right"]] = Rotation.from_rotvec([0.0, 0.0, down]).as_matrix()
    rot[ELBOWS["left"]] = Rotation.from_rotvec([0.0, -bend, 0.0]).as_matrix()
    rot[ELBOWS["right"]] = Rotation.from_rotvec([0.0, bend, 0.0]).as_matrix()
    stand = Pose(rot[None], k.root.copy())
    _, g_joints = forward_kinematics(rig, k)
    _, s_joints = forward_kinematics(rig, stand)
    shift = g_joints[0, list(ANKLES)].mean(0) - s_joints[0, list(ANKLES)].mean(0)
    stand.root[0, :2] += shift[:2]
    stand.root[0, 2] += skin(rig, k)[0, :, 2].min() - skin(rig, stand)[0, :, 2].min()
    return stand


def place_wrist(rig: Rig, pose: Pose, side: str, target: np.ndarray, iterations: int = 40) -> Pose:
    """``pose`` (one frame) with the ``side`` collar, shoulder and elbow turned so that the wrist joint is at
    ``target`` (least squares, damped towards the given turns) and the wrist turned back to its global
    orientation, so the hand keeps its orientation."""
    collar, shoulder, elbow, wrist = ARM_CHAIN[side]
    arm = [collar, shoulder, elbow]
    tree = KinematicTree(rig.parents.tolist())
    rest = torch.as_tensor(rig.rest_joints[None])
    base = torch.as_tensor(pose.rotations[:1])
    shift = torch.as_tensor(pose.root[0] - rig.rest_joints[0])
    goal = torch.as_tensor(np.asarray(target, dtype=np.float64))
    delta = torch.zeros(len(arm), 3, dtype=torch.float64, requires_grad=True)

    def rotations() -> torch.Tensor:
        r = base.clone()
        r[0, arm] = base[0, arm] @ axis_angle_to_matrix(delta)
        return r

    opt = torch.optim.LBFGS([delta], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-12, tolerance_change=1e-14)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        _, pos = tree.chain(rotations(), rest)
        loss = ((pos[0, wrist] + shift - goal) ** 2).sum() + 1e-5 * (delta ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        r = rotations()
        before, _ = tree.chain(base, rest)
        after, _ = tree.chain(r, rest)
        # wrist local = (new parent global)ᵀ · (old wrist global)
        r[0, wrist] = after[0, elbow].transpose(0, 1) @ before[0, wrist]
    return Pose(r.numpy(), pose.root[:1].copy())


def _slerp_frames(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Per-joint slerp of local rotations a, b [J, 3, 3] at fractions s [n] → [n, J, 3, 3]."""
    out = np.empty((len(s), *a.shape))
    for j in range(a.shape[0]):
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a[j], b[j]])))
        out[:, j] = slerp(s).as_matrix()
    return out


def reach_clip(rig: Rig, grasp: Pose, side: str, approach_direction: np.ndarray,
               spec: ClipSpec = ClipSpec()) -> Clip:
    """The keyframed reach from :func:`standing_pose` to ``grasp`` (one frame) for the ``side`` hand coming in
    along ``approach_direction`` (unit, object → hand)."""
    a = np.asarray(approach_direction, dtype=np.float64)
    a = a / np.linalg.norm(a)
    wrist = ARM_CHAIN[side][3]
    _, joints = forward_kinematics(rig, grasp)
    grasp_wrist = joints[0, wrist]
    n_reach = max(2, round(spec.reach_s * spec.fps))
    n_approach = max(1, round(spec.approach_s * spec.fps))
    # approach keyframes, solved from the grasp outwards so that each starts from its neighbour
    out_s = np.arange(n_approach, 0, -1) / n_approach  # 1 … 1/n: fraction of the way out
    solved: dict[float, Pose] = {}
    current = grasp
    for s in sorted(out_s):
        current = place_wrist(rig, current, side, grasp_wrist + s * spec.approach_m * a)
        solved[s] = current
    pre = solved[1.0].rotations[0].copy()
    pre[list(FINGERS[side])] = np.eye(3)  # open fingers
    stand = standing_pose(rig, grasp, spec)
    s = _ease(np.arange(n_reach + 1) / n_reach)
    reach_rot = _slerp_frames(stand.rotations[0], pre, s)
    reach_root = stand.root[0] + s[:, None] * (grasp.root[0] - stand.root[0])
    approach_rot = []
    for i, frac in enumerate(out_s[1:], start=1):
        r = solved[frac].rotations[0].copy()
        closing = i / n_approach
        r[list(FINGERS[side])] = _slerp_frames(pre[list(FINGERS[side])], grasp.rotations[0, list(FINGERS[side])],
                                               np.array([closing]))[0]
        approach_rot.append(r)
    rotations = np.concatenate([reach_rot, np.asarray(approach_rot).reshape(-1, *pre.shape),
                                grasp.rotations[:1]])
    roots = np.concatenate([reach_root, np.repeat(grasp.root[:1], len(approach_rot) + 1, 0)])
    pose = Pose(rotations, roots)
    lowest = skin(rig, pose)[:, :, 2].min(1)
    pose.root[:-1, 2] += lowest[-1] - lowest[:-1]
    pose.rotations[-1], pose.root[-1] = grasp.rotations[0], grasp.root[0]
    times = np.arange(len(pose)) / spec.fps
    return Clip(times, pose, spec)
