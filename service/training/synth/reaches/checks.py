"""Verification of solved candidates on the full smplx mesh, after canonicalisation: wrist and arm-direction errors,
balance (centre of mass over the support), trunk lean, joint limits, gaze angle, arm-torso clearance, kneeling
contact."""

from __future__ import annotations

import numpy as np
import torch

from service.core.bodies.joints import ELBOW, WRIST
from service.training.synth.reaches.balance import support_margin, trunk_lean_deg, volume_centroid
from service.training.synth.reaches.capsules import TORSO_RADII, capsule_depth, torso_capsules
from service.training.synth.reaches.config import GENDERS, NUM_BODY, ReachSynthConfig
from service.training.synth.reaches.kit import BodyKit, body_kit
from service.training.synth.reaches.limits import limit_excess
from service.training.synth.reaches.records import canonicalise
from service.training.synth.reaches.starts import Batch

R_WRIST, R_ELBOW = WRIST["right"], ELBOW["right"]


def torso_clearance(verts: np.ndarray, joints: np.ndarray, kit: BodyKit) -> np.ndarray:
    """Deepest intrusion (m) of arm vertices into the torso capsules (shrunk body), [B]; 0 when clear."""
    sub = kit.subset
    arms = np.nonzero(kit.sub_arm_l | kit.sub_arm_r)[0]
    pts = torch.as_tensor(verts[:, sub[arms]])
    T = torch.as_tensor(joints[:, :NUM_BODY])
    a, b = torso_capsules(T)
    r = torch.tensor(TORSO_RADII, dtype=pts.dtype).expand(len(pts), -1) - 0.02
    return capsule_depth(pts, a, b, r).amax((1, 2)).numpy()


def verify(batch: Batch, fullpose: np.ndarray, transl: np.ndarray, pre: np.ndarray, cfg: ReachSynthConfig
           ) -> tuple[dict[str, np.ndarray], np.ndarray, dict[str, np.ndarray]]:
    """Canonicalise the candidates ``pre`` selects (``fullpose`` [N,165] and ``transl`` [N,3] updated in place), pose
    them with smplx and measure them → (metrics [N] each, NaN where not measured; arm directions [N,3]; pass flags
    per check)."""
    n = len(batch.height)
    metrics = {k: np.full(n, np.nan) for k in ("wrist_error", "direction_error_deg", "com_margin", "gaze_error_deg",
                                               "limit_excess", "torso", "height", "wrist_x", "wrist_z",
                                               "kneel_gap", "trunk_lean_deg")}
    dirs = np.zeros((n, 3))
    for g, gname in enumerate(GENDERS):
        idx = np.nonzero((batch.gender == g) & pre)[0]
        if not len(idx):
            continue
        kit = body_kit(gname)
        fp, tl, verts, joints = canonicalise(gname, fullpose[idx], transl[idx], batch.betas[idx])
        fullpose[idx], transl[idx] = fp, tl
        w, e = joints[:, R_WRIST], joints[:, R_ELBOW]
        tgt = np.zeros_like(w)
        tgt[:, 1] = batch.height[idx]
        metrics["wrist_error"][idx] = np.linalg.norm(w - tgt, axis=1)
        metrics["height"][idx] = w[:, 1]
        metrics["wrist_x"][idx], metrics["wrist_z"][idx] = w[:, 0], w[:, 2]
        d = (e - w) / np.linalg.norm(e - w, axis=1, keepdims=True)
        dirs[idx] = d
        metrics["direction_error_deg"][idx] = np.degrees(np.arccos(np.clip((d * batch.direction[idx]).sum(1), -1,
                                                                           1)))
        com = volume_centroid(verts, kit.faces)
        metrics["com_margin"][idx] = support_margin(verts, com, cfg.floor_contact_m)
        metrics["trunk_lean_deg"][idx] = trunk_lean_deg(joints)
        gz = verts[:, kit.gaze[1]] - verts[:, kit.gaze[0]]
        to = tgt - verts[:, kit.gaze[1]]
        cosg = (gz * to).sum(1) / np.linalg.norm(gz, axis=1) / np.linalg.norm(to, axis=1)
        metrics["gaze_error_deg"][idx] = np.degrees(np.arccos(np.clip(cosg, -1, 1)))
        metrics["limit_excess"][idx] = limit_excess(fp[:, 3:66])
        metrics["torso"][idx] = torso_clearance(verts, joints, kit)
        knee_y = np.stack([verts[:, kit.subset[kit.part_index[k]], 1].min(1) for k in ("knee_l", "knee_r")], 1)
        metrics["kneel_gap"][idx] = (np.where(batch.kneel[idx] > 0, knee_y, 0.0)).max(1)
    checks = {
        "wrist": metrics["wrist_error"] <= cfg.wrist_tol_m,
        "direction": metrics["direction_error_deg"] <= cfg.direction_tol_deg,
        "balance": metrics["com_margin"] >= cfg.com_margin_m,
        "lean": metrics["trunk_lean_deg"] <= cfg.max_lean_deg,
        "gaze": metrics["gaze_error_deg"] <= cfg.gaze_tol_deg,
        "limits": metrics["limit_excess"] <= cfg.limit_tol_rad,
        "torso": metrics["torso"] <= cfg.torso_clearance_m,
        "kneel": (metrics["kneel_gap"] <= cfg.kneel_contact_m) | (not cfg.require_kneel_contact),
    }
    return metrics, dirs, checks
