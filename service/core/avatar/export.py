"""``avatar.glb`` of one whole-body sample: rig, reach clip, influences, correctives and the writer in one call,
with a report of what cutting the influences and baking the correctives costs (also in the file's
``asset.extras``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import ArrayLike

from service.core.avatar.correctives import pose_corrective_targets
from service.core.avatar.gltf import avatar_gltf
from service.core.avatar.reach_clip import ClipSpec, reach_clip
from service.core.avatar.rig import influences, params_pose, skin, smplx_rig
from service.core.bodies.models import SmplxBody
from service.core.export import PART_COLOURS
from service.core.render import PALETTE

INFLUENCES = (4, 8)  # joints per vertex: 8 carries every stand-in weight; 4 is what three.js and many engines take


@dataclass
class AvatarFile:
    data: bytes
    report: dict


def skinning_report(weights_error_m: np.ndarray, truncated: np.ndarray, k: int) -> dict:
    """What cutting the weights to ``k`` influences moves: per keyframe and vertex distances [K, V] (m)."""
    last = weights_error_m[-1]
    return {"influences": k, "vertices_truncated": int(truncated.sum()),
            "grasp_error_mm": {"max": 1000.0 * float(last.max()), "mean": 1000.0 * float(last.mean())},
            "clip_error_mm": {"max": 1000.0 * float(weights_error_m.max()),
                              "mean": 1000.0 * float(weights_error_m.mean())}}


def avatar_glb(body: SmplxBody, smplx_params: Mapping[str, ArrayLike], side: str, approach_direction: ArrayLike,
               statics: Sequence[tuple[str, trimesh.Trimesh]] = (), *, num_influences: int = 8,
               spec: ClipSpec = ClipSpec(), generator: str = "grasp-service") -> AvatarFile:
    """The GLB of ``body`` posed by ``smplx_params`` (world SMPL-X, DESIGN §3) grasping with the ``side`` hand that
    came in along ``approach_direction``, with the named world ``statics`` beside it."""
    if num_influences not in INFLUENCES:
        raise ValueError(f"influences must be one of {INFLUENCES}")
    rig = smplx_rig(body, smplx_params.get("betas"), smplx_params.get("expression"))
    grasp = params_pose(rig, smplx_params)
    clip = reach_clip(rig, grasp, side, np.asarray(approach_direction, dtype=np.float64), spec)
    cut = influences(rig.weights, num_influences)
    full = skin(rig, clip.pose)
    error = np.linalg.norm(skin(rig, clip.pose, weights=cut.dense(len(rig.names))) - full, axis=2)
    morphs = pose_corrective_targets(rig, clip.pose.rotations)
    report = {"skinning": skinning_report(error, cut.truncated, num_influences),
              "pose_correctives": {"morph_targets": len(morphs.names), "max_error_mm": 1000.0 * morphs.max_error_m},
              "clip": {"name": "reach", "fps": spec.fps, "keyframes": len(clip.times),
                       "duration_s": clip.duration_s, "approach_m": spec.approach_m, "side": side},
              "frame": "glTF y-up, metres; node 'world' rotates the request's z-up world"}
    parts = [(name, mesh, PART_COLOURS.get(name, PALETTE["receptacle"])) for name, mesh in statics]
    data = avatar_gltf(rig, clip, cut, morphs, parts, body_colour=PALETTE["body"], extras=report,
                       generator=generator)
    return AvatarFile(data, report)
