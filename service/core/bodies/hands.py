"""Moving a hand between a SMPL-X body and a MANO model through the vertex correspondence (annotations.json).

* :func:`hand_on_body` — the MANO parameters whose hand lies on a posed body's hand: the finger pose is the body's
  hand pose, the wrist rotation and translation come from a rigid (Kabsch) fit of the MANO vertices onto the
  body's hand vertices. For the stand-in, whose hands are cut from the body, the fit is exact (to float round-off).
* :func:`body_to_hand` — the other way: the body parameters (wrist rotation, hand pose, body translation changed,
  nothing else) that put the body's hand onto a given MANO hand.

Vertex ``i`` of the MANO model of a side matches body vertex ``correspondence[i]``; for the left hand that is the
x-mirrored right MANO vertex ``i`` (DESIGN §3, research notes §3.6).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from service.core.bodies.joints import LEFT_WRIST, RIGHT_WRIST, SMPLX_PARENTS
from service.core.bodies.kinematics import KinematicTree
from service.core.bodies.models import ManoHand, SmplxBody
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle


def correspondence(annotations: dict, side: str) -> np.ndarray:
    return np.asarray(annotations["smplx"][f"{side}_hand_vertices"], dtype=np.int64)


def _kabsch(src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rotation R [B,3,3] with dst ≈ R·(src − mean(src)) + mean(dst); also returns both means [B,3]."""
    ms, md = src.mean(1), dst.mean(1)
    h = (src - ms[:, None]).transpose(1, 2) @ (dst - md[:, None])
    u, _, vt = torch.linalg.svd(h)
    d = torch.sign(torch.det(vt.transpose(1, 2) @ u.transpose(1, 2)))
    diag = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    r = vt.transpose(1, 2) @ diag @ u.transpose(1, 2)
    return r, ms, md


def global_rotations(full_pose: torch.Tensor, parents: Sequence[int] = SMPLX_PARENTS) -> torch.Tensor:
    """World rotation of every joint [B,J,3,3] from a full axis-angle pose [B, 3J]."""
    return KinematicTree(parents).rotations(axis_angle_to_matrix(full_pose.reshape(full_pose.shape[0], -1, 3)))


def hand_on_body(body: SmplxBody, hand: ManoHand, body_params: dict, annotations: dict,
                 betas_shared: bool | None = None) -> dict[str, torch.Tensor]:
    """MANO parameters (global_orient, hand_pose, transl, betas) that put ``hand`` on the posed body's hand.

    ``betas_shared``: give the hand the body's betas (true for the stand-in, whose hand shares the body's shape
    space; the licensed MANO and SMPL-X betas mean different things, so official hands get zero betas)."""
    side = hand.side
    if betas_shared is None:
        betas_shared = body.asset.provenance == "standin" and hand.asset.provenance == "standin"
    out = body(**body_params)
    b = out.vertices.shape[0]
    hand_pose = out.full_pose.reshape(b, 55, 3)[:, 40:55] if side == "right" else out.full_pose.reshape(b, 55, 3)[
        :, 25:40]
    hand_pose = hand_pose.reshape(b, 45)
    betas = body_params.get("betas")
    betas = (torch.as_tensor(np.asarray(betas) if not isinstance(betas, torch.Tensor) else betas,
                             dtype=hand.dtype).reshape(-1, 10).expand(b, -1)
             if betas_shared and betas is not None else torch.zeros(b, 10, dtype=hand.dtype))
    local = hand(hand_pose=hand_pose, betas=betas)
    target = out.vertices[:, torch.as_tensor(correspondence(annotations, side))]
    r, ms, md = _kabsch(local.vertices, target)
    j0 = local.joints[:, 0]
    # MANO: v = R (v_local − J0) + J0 + transl; choose transl so that R(ms − J0) + J0 + transl = md
    transl = md - (r @ (ms - j0)[..., None])[..., 0] - j0
    return {"global_orient": matrix_to_axis_angle(r), "hand_pose": hand_pose, "transl": transl, "betas": betas}


def body_to_hand(body: SmplxBody, hand: ManoHand, body_params: dict, hand_params: dict,
                 annotations: dict) -> dict[str, torch.Tensor]:
    """Body parameters whose hand coincides with the MANO hand ``hand_params``: the side's wrist rotation and hand
    pose are replaced and the body is translated; every other parameter is kept."""
    side = hand.side
    wrist = RIGHT_WRIST if side == "right" else LEFT_WRIST
    params = {k: torch.as_tensor(np.asarray(v) if not isinstance(v, torch.Tensor) else v, dtype=body.dtype)
              for k, v in body_params.items() if v is not None}
    for k, v in params.items():
        params[k] = v.reshape(1, -1) if v.ndim == 1 else v
    hp = {k: torch.as_tensor(np.asarray(v) if not isinstance(v, torch.Tensor) else v, dtype=hand.dtype)
          for k, v in hand_params.items() if v is not None}
    hp = {k: v.reshape(1, -1) if v.ndim == 1 else v for k, v in hp.items()}
    b = max(max((v.shape[0] for v in params.values()), default=1), max(v.shape[0] for v in hp.values()))
    params = {k: v.expand(b, -1).clone() for k, v in params.items()}
    hp = {k: v.expand(b, -1) for k, v in hp.items()}
    params[f"{side}_hand_pose"] = hp["hand_pose"].clone()
    # the rotation from the MANO frame to the body's wrist frame, from the two rest hands (identity for the stand-in)
    rest_params = {"betas": params["betas"]} if "betas" in params else {}
    rest = hand_on_body(body, hand, {**rest_params, f"{side}_hand_pose": hp["hand_pose"]}, annotations)
    r_off = axis_angle_to_matrix(rest["global_orient"])  # body wrist frame at rest -> MANO frame
    out = body(**params)
    g = global_rotations(out.full_pose)
    r_target = axis_angle_to_matrix(hp["global_orient"]) @ r_off.transpose(1, 2)
    local = g[:, SMPLX_PARENTS[wrist]].transpose(1, 2) @ r_target
    body_pose = params.get("body_pose", torch.zeros(b, 63, dtype=body.dtype)).clone().reshape(b, 21, 3)
    body_pose[:, wrist - 1] = matrix_to_axis_angle(local)
    params["body_pose"] = body_pose.reshape(b, 63)
    out = body(**params)
    mano = hand(**hp)
    corr = torch.as_tensor(correspondence(annotations, side))
    shift = (mano.vertices - out.vertices[:, corr]).mean(1)
    params["transl"] = params.get("transl", torch.zeros(b, 3, dtype=body.dtype)) + shift
    return params
