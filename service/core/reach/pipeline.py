"""The CReach stage's entry point: SMPL-X bodies whose wrist reaches world targets with the arm along given
directions — CReach samples in its canonical frame (:mod:`~service.core.reach.placement` puts them in the world),
then the correction (:mod:`~service.core.reach.correction`) settles the wrist, the arm and the feet."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import ArrayLike

from service.core.bodies.joints import ELBOW, WRIST
from service.core.bodies.kinematics import SubsetSkinner
from service.core.bodies.mass import vertex_masses
from service.core.bodies.registry import body_model_id
from service.core.cache import once_per
from service.core.errors import CoreError
from service.core.nets import creach
from service.core.plausibility import plausibility, regions_of
from service.core.reach.correction import CorrectionConfig, correct_reach, lowest_z
from service.core.reach.placement import canonical_conditions, world_from_canonical
from service.core.reach.stance import STANCE, StanceConfig, steady

if TYPE_CHECKING:
    from service.core.bodies.models import SmplxBody
    from service.core.bundle import ModelBundle


def measure_reach(body: SmplxBody, params: dict[str, np.ndarray], targets: np.ndarray, hand: str) -> tuple[np.ndarray,
                                                                                                np.ndarray]:
    """Pose world parameters and return (arm directions [N, 3], wrist errors [N] in metres)."""
    with torch.no_grad():
        joints = body(**{k: torch.as_tensor(v, dtype=body.dtype) for k, v in params.items()}).joints.double()
    arm = creach.arm_direction(joints, hand).numpy()
    wrist = joints[:, WRIST[hand]].numpy()
    return arm, np.linalg.norm(wrist - np.asarray(targets, dtype=np.float64), axis=1)




@dataclass
class ReachResult:
    """World-frame SMPL-X bodies (DESIGN §3, axis-angle, rows [N, ...]) and what each achieved."""

    params: dict[str, np.ndarray]
    gender: str
    body_model: str
    hand: str
    arm_direction: np.ndarray  # [N,3] achieved unit wrist→elbow
    requested_direction: np.ndarray  # [N,3]
    targets: np.ndarray  # [N,3]
    wrist_error_m: np.ndarray  # [N]
    lowest_z_m: np.ndarray  # [N] lowest vertex height (0 = on the floor)
    plausibility: list[dict]  # [N] balance, support and trunk lean (:func:`~service.core.plausibility.plausibility`)
    z: np.ndarray  # [N,8] latent samples
    corrected: bool = True
    timing_ms: dict[str, float] = field(default_factory=dict)

    @property
    def direction_error_deg(self) -> np.ndarray:
        cos = np.clip((self.arm_direction * self.requested_direction).sum(1), -1.0, 1.0)
        return np.degrees(np.arccos(cos))


def body_skinner(body: SmplxBody) -> tuple[SubsetSkinner, bool]:
    """The skinner of all of ``body``'s vertices (built once per body), and whether skinning without pose
    correctives is exact for it (the stand-in's correctives are all zero)."""

    def build() -> tuple[SubsetSkinner, bool]:
        nv = body.model.v_template.shape[0]
        posedirs = getattr(body.model, "posedirs", None)
        return SubsetSkinner([body.model], np.arange(nv)), posedirs is None or not bool(posedirs.abs().max() > 0)

    return once_per(body, "body-skinner", build)


def vertex_masses_of(body: SmplxBody) -> torch.Tensor:
    """The rest-pose vertex masses of ``body`` (:func:`~service.core.bodies.mass.vertex_masses`), found once."""
    def build() -> torch.Tensor:
        rest = body.model.v_template.detach().double().cpu().numpy()
        return torch.as_tensor(vertex_masses(rest, body.faces), dtype=torch.float32)

    return once_per(body, "vertex-masses", build)


REDRAWS = 2  # new latent draws for a corrected body still unbalanced (docs/decisions/reach-stance.md)
REDRAW_WRIST_SLACK_M = 0.02  # a balanced redraw may put the wrist this much farther off the target


def reaching_bodies(bundle: ModelBundle, targets: ArrayLike, approach: ArrayLike, hand: str, *, gender: str = "neutral",
                    betas: ArrayLike | None = None,
                    num_samples: int = 1, seed: int = 0, correct: bool = True,
                    correction: CorrectionConfig | None = None,
                    stance: StanceConfig | None = STANCE, redraws: int = REDRAWS) -> ReachResult:
    """SMPL-X bodies whose ``hand`` ('right'|'left') wrist reaches each world target [N,3] with the arm along the
    matching approach direction [N,3] (unit wrist→elbow, pointing where the hand comes from), seeded.

    Each (target, approach) row is sampled ``num_samples`` times (rows i·num_samples … of the result). CReach
    (``bundle.network('creach')``) proposes the body in its canonical frame, the placement of research notes §1.6
    moves it to the world, then, with ``correct``, the lowest vertex is put on the floor, damped Gauss-Newton steps
    on the spine and the reaching arm (:func:`correct_reach`) put the wrist on the target and the arm along the
    direction, and the floor is snapped again (exactly, on the full mesh). ``betas`` [10] or [N,10] (default 0).
    A corrected body still unbalanced is drawn again from another latent, up to ``redraws`` times, and the first
    balanced draw replaces it (:func:`redraw_unbalanced`).
    """
    t0 = time.perf_counter()
    if hand not in WRIST:
        raise CoreError("hand must be 'right' or 'left'", field="hand", code="invalid_hand")
    targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    approach = np.atleast_2d(np.asarray(approach, dtype=np.float64))
    rows = max(len(targets), len(approach))
    targets = np.broadcast_to(targets, (rows, 3))
    approach = np.broadcast_to(approach, (rows, 3))
    norm = np.linalg.norm(approach, axis=1, keepdims=True)
    if not (np.isfinite(targets).all() and np.isfinite(approach).all()) or (norm < 1e-9).any():
        raise CoreError("targets and approach directions must be finite and non-zero", field="approach_direction")
    targets = np.repeat(targets, num_samples, axis=0)
    unit = np.repeat(approach / norm, num_samples, axis=0)
    n = len(targets)
    b = np.zeros((1, creach.N_BETAS)) if betas is None else np.atleast_2d(np.asarray(betas, dtype=np.float64))
    if b.shape[1] != creach.N_BETAS or not np.isfinite(b).all():
        raise CoreError(f"betas must be {creach.N_BETAS} finite numbers", field="betas")
    if len(b) not in (1, rows):
        raise CoreError(f"betas must have 1 or {rows} rows", field="betas")
    b = np.broadcast_to(b, (rows, creach.N_BETAS)).repeat(num_samples, axis=0)
    asset_id = body_model_id(bundle.bodies, gender)
    body = bundle.bodies.get(asset_id)
    net = bundle.network("creach")
    full, exact = body_skinner(body)
    t1 = time.perf_counter()

    cond = canonical_conditions(targets, unit)
    dtype = torch.float32
    gen = torch.Generator().manual_seed(int(seed))
    betas_t = torch.as_tensor(b, dtype=dtype)
    g0 = torch.zeros(n, dtype=torch.long)
    with torch.no_grad():
        out = net.sample(torch.as_tensor(cond.wrist_height, dtype=dtype), torch.as_tensor(cond.direction, dtype=dtype),
                         betas_t, torch.full((n,), creach.GRASP_TYPE[hand], dtype=dtype), generator=gen)
        t2 = time.perf_counter()
        rot = out["rotmats"].double()
        canon_t = out["trans"].double().numpy() + np.concatenate(
            [np.zeros((n, 1)), cond.wrist_height, np.zeros((n, 1))], axis=1)
        rest = full.rest_joints(betas_t, g0)
        orient, transl = world_from_canonical(rot[:, 0].numpy(), canon_t, rest[:, 0].double().numpy(), targets,
                                              cond.yaw, cond.wrist_height)
        rot[:, 0] = torch.as_tensor(orient)
        rot32 = rot.to(dtype)
        transl_t = torch.as_tensor(transl, dtype=dtype)
        if correct:
            transl_t[:, 2] -= lowest_z(full, rot32, betas_t, g0, transl_t)
            targets_t, unit_t = torch.as_tensor(targets, dtype=dtype), torch.as_tensor(unit, dtype=dtype)
            rot32 = correct_reach(full, rot32, transl_t, betas_t, targets_t, unit_t, hand, correction)
            if stance is not None:
                regions = regions_of(body)
                rot32, transl_t = steady(full, vertex_masses_of(body), (regions.legs["left"], regions.legs["right"]),
                                         rot32, transl_t, betas_t, g0, targets_t, unit_t, hand, stance)
        t3 = time.perf_counter()
        params = {k: v.numpy().astype(np.float64) for k, v in creach.split_fullpose(rot32).items()}
        params["transl"] = transl_t.numpy().astype(np.float64)
        params["betas"] = np.array(b, dtype=np.float64)
        params["expression"] = np.zeros((n, 10))
        if exact:  # joints from the kinematic chain, every vertex skinned: exact, and cheaper
            g_rot, pos, rest = full.fk(rot32, betas_t, g0)
            joints = (pos + transl_t[:, None]).double().numpy()
            verts = (full.skin(g_rot, pos, rest, betas_t, g0) + transl_t[:, None]).double().numpy()
        else:
            posed = body(**{k: torch.as_tensor(v, dtype=body.dtype) for k, v in params.items()})
            verts = posed.vertices.double().numpy()
            joints = posed.joints[:, :creach.N_JOINTS].double().numpy()
    verts_z = verts[..., 2].min(1)
    regions = regions_of(body)
    if correct:
        params["transl"][:, 2] -= verts_z
        joints[..., 2] -= verts_z[:, None]
        verts[..., 2] -= verts_z[:, None]
        verts_z = np.zeros_like(verts_z)
    plaus = [plausibility(v, body.faces, j, regions) for v, j in zip(verts, joints, strict=True)]
    wrist = joints[:, WRIST[hand]]
    arm = joints[:, ELBOW[hand]] - wrist
    arm /= np.linalg.norm(arm, axis=1, keepdims=True) + 1e-12
    t4 = time.perf_counter()
    ms = 1000.0
    result = ReachResult(params=params, gender=gender, body_model=asset_id, hand=hand, arm_direction=arm,
                       requested_direction=unit, targets=targets, wrist_error_m=np.linalg.norm(wrist - targets, axis=1),
                       lowest_z_m=verts_z, plausibility=plaus, z=out["z"].numpy(), corrected=correct,
                       timing_ms={"setup": (t1 - t0) * ms, "network": (t2 - t1) * ms, "correction": (t3 - t2) * ms,
                                  "measure": (t4 - t3) * ms, "total": (t4 - t0) * ms})
    if correct and stance is not None and redraws > 0:
        result = redraw_unbalanced(bundle, result, b, seed, redraws, correction, stance)
        result.timing_ms["total"] = (time.perf_counter() - t0) * ms
    return result


def redraw_unbalanced(bundle: ModelBundle, result: ReachResult, betas: np.ndarray, seed: int, redraws: int,
                      correction: CorrectionConfig | None, stance: StanceConfig) -> ReachResult:
    """``result`` with each unbalanced body replaced by the first balanced one of up to ``redraws`` new latent
    draws for the same target (seeded from ``seed`` and the attempt) whose wrist lies at most
    ``REDRAW_WRIST_SLACK_M`` farther off it; bodies no draw balances stay as they were."""
    rows = np.flatnonzero([not p["balanced"] for p in result.plausibility])
    for attempt in range(1, redraws + 1):
        if not len(rows):
            break
        again = reaching_bodies(bundle, result.targets[rows], result.requested_direction[rows], result.hand,
                                gender=result.gender, betas=betas[rows], seed=redraw_seed(seed, attempt),
                                correction=correction, stance=stance, redraws=0)
        better = (np.array([p["balanced"] for p in again.plausibility])
                  & (again.wrist_error_m <= result.wrist_error_m[rows] + REDRAW_WRIST_SLACK_M))
        take, src = rows[better], np.flatnonzero(better)
        for key, value in result.params.items():
            value[take] = again.params[key][src]
        for name in ("arm_direction", "wrist_error_m", "lowest_z_m", "z"):
            getattr(result, name)[take] = getattr(again, name)[src]
        for i, j in zip(take, src, strict=True):
            result.plausibility[i] = again.plausibility[j]
        rows = rows[~better]
    return result


def redraw_seed(seed: int, attempt: int) -> int:
    """The latent seed of a body's ``attempt``-th redraw."""
    return (int(seed) * 7919 + 104729 * attempt) % (2**31 - 1)
