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

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from service.core import rotations
from service.core.bodies.joints import ARM_CHAIN, ELBOW, WRIST
from service.core.bodies.kinematics import SubsetSkinner
from service.core.cache import once_per
from service.core.errors import CoreError
from service.core.nets import creach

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


@dataclass
class ReachingBodies:
    """World-frame SMPL-X parameters (axis-angle, DESIGN §3) and what was achieved."""

    params: dict[str, np.ndarray]
    arm_direction: np.ndarray  # [N, 3] achieved wrist→elbow unit vectors
    wrist_error_m: np.ndarray  # [N]
    z: np.ndarray  # [N, 8] latent samples


def generate_reaching_bodies(net: creach.CReach, body, targets: np.ndarray, approach: np.ndarray, hand: str, *,
                             betas: np.ndarray | None = None, seed: int = 0) -> ReachingBodies:
    """Sample CReach for each (target, approach) row and place the bodies in the world.

    ``body`` is a :class:`service.core.bodies.models.SmplxBody` of the wanted gender; ``hand`` 'right'|'left'.
    """
    cond = canonical_conditions(targets, approach)
    n = len(cond.direction)
    betas = np.zeros((n, creach.N_BETAS)) if betas is None else np.broadcast_to(betas, (n, creach.N_BETAS))
    dtype = torch.float32
    gen = torch.Generator().manual_seed(int(seed))
    out = net.sample(torch.as_tensor(cond.wrist_height, dtype=dtype), torch.as_tensor(cond.direction, dtype=dtype),
                     torch.as_tensor(betas, dtype=dtype), torch.full((n,), creach.GRASP_TYPE[hand], dtype=dtype),
                     generator=gen)
    rotmats = out["rotmats"].double()
    params = {k: v.numpy() for k, v in creach.split_fullpose(rotmats).items()}
    canon_t = out["trans"].double().numpy() + np.concatenate(
        [np.zeros((n, 1)), cond.wrist_height, np.zeros((n, 1))], axis=1)
    pelvis = body.rest_joints(torch.as_tensor(betas, dtype=body.dtype))[:, 0].double().numpy()
    orient, transl = world_from_canonical(rotmats[:, 0].numpy(), canon_t, pelvis, targets, cond.yaw,
                                          cond.wrist_height)
    params["global_orient"] = rotations.matrix_to_axis_angle(torch.as_tensor(orient)).numpy()
    params["transl"] = transl
    params["betas"] = np.array(betas, dtype=np.float64)
    params["expression"] = np.zeros((n, 10))
    measured = measure_reach(body, params, targets, hand)
    return ReachingBodies(params=params, arm_direction=measured[0], wrist_error_m=measured[1], z=out["z"].numpy())


def measure_reach(body, params: dict[str, np.ndarray], targets: np.ndarray, hand: str) -> tuple[np.ndarray,
                                                                                                np.ndarray]:
    """Pose world parameters and return (arm directions [N, 3], wrist errors [N] in metres)."""
    with torch.no_grad():
        joints = body(**{k: torch.as_tensor(v, dtype=body.dtype) for k, v in params.items()}).joints.double()
    arm = creach.arm_direction(joints, hand).numpy()
    wrist = joints[:, WRIST[hand]].numpy()
    return arm, np.linalg.norm(wrist - np.asarray(targets, dtype=np.float64), axis=1)


# ----------------------------------------------------------------------------------------------------------------
# reaching_bodies: the service's entry point (network, placement, correction, measurement)
# ----------------------------------------------------------------------------------------------------------------

SPINE_JOINTS = (3, 6, 9)
GENDERS = ("neutral", "female", "male")


@dataclass
class CorrectionConfig:
    """Levenberg-Marquardt on the spine and the reaching arm (see :func:`correct_reach`)."""

    steps: int = 12
    direction_weight: float = 0.5  # residual weight of the unit arm-direction error (1 deg ≈ 0.9 cm of wrist)
    spine_prior: float = 3e-3  # cost per rad² of turning a spine joint away from the network's pose
    arm_prior: float = 1e-4  # the same for the collar, shoulder and elbow
    damping: float = 1e-4  # initial Levenberg-Marquardt damping (x0.3 after a step that lowers the cost, x10 after
    # one that does not, which is then undone)
    max_step_rad: float = 0.5
    tolerance_m: float = 1e-3  # stop early once every wrist is this close and every arm within tolerance_deg
    tolerance_deg: float = 0.1


def _chain_fk(local: torch.Tensor, rel: torch.Tensor, root: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Global rotations [B,C,3,3] and positions [B,C,3] along one kinematic chain (root first) from its local
    rotations [B,C,3,3], the rest offsets of each joint from its parent [B,C,3] and the root position [B,3]."""
    g, p = [local[:, 0]], [root]
    for i in range(1, local.shape[1]):
        p.append(p[-1] + (g[-1] @ rel[:, i, :, None])[..., 0])
        g.append(g[-1] @ local[:, i])
    return torch.stack(g, 1), torch.stack(p, 1)


def _reach_residuals(local: torch.Tensor, rel: torch.Tensor, root: torch.Tensor, targets: torch.Tensor,
                     directions: torch.Tensor, direction_weight: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Residuals [B,6] (wrist − target, weighted unit-direction error) and their Jacobian [B,6,18] in the local
    axis-angle increments of the chain's joints 1–6 (spine1–3, collar, shoulder, elbow); the chain ends with the
    elbow and the wrist."""
    g_rot, pos = _chain_fk(local, rel, root)
    w, e = pos[:, -1], pos[:, -2]
    arm = e - w
    length = arm.norm(dim=-1, keepdim=True)
    d = arm / length
    r = torch.cat([w - targets, direction_weight * (d - directions)], dim=1)
    axes = g_rot[:, 1:-1].transpose(-1, -2)  # [B,K,3 (axis i),3]: the world axis of the local e_i
    piv = pos[:, 1:-1, None]
    dw = torch.linalg.cross(axes, (w[:, None, None] - piv).expand_as(axes), dim=-1)
    de = torch.linalg.cross(axes, (e[:, None, None] - piv).expand_as(axes), dim=-1)
    proj = torch.eye(3, dtype=local.dtype) - d[:, :, None] * d[:, None, :]
    dd = torch.einsum("bij,bkaj->bkai", proj, de - dw) / length[:, None, None]
    jac = torch.cat([dw, direction_weight * dd], dim=-1).reshape(len(local), -1, 6).transpose(1, 2)
    return r, jac


def _lowest_z(skin: SubsetSkinner, rot: torch.Tensor, betas: torch.Tensor, gender: torch.Tensor,
              transl: torch.Tensor) -> torch.Tensor:
    """Height of each body's lowest (skinned) vertex [B]."""
    g_rot, pos, rest = skin.fk(rot, betas, gender)
    return skin.skin(g_rot, pos, rest, betas, gender, slice(2, 3))[..., 0].min(1).values + transl[:, 2]


def correct_reach(skin: SubsetSkinner, rotmats: torch.Tensor, transl: torch.Tensor, betas: torch.Tensor,
                  targets: torch.Tensor, directions: torch.Tensor, hand: str,
                  cfg: CorrectionConfig | None = None) -> torch.Tensor:
    """Move the reaching wrist onto ``targets`` [B,3] and the arm along ``directions`` [B,3] (unit wrist→elbow) by
    Levenberg-Marquardt steps on the local rotations of spine1–3 and of the arm's collar, shoulder and elbow, held
    near the network's pose by a Tikhonov prior (stronger on the spine); returns the corrected local rotations
    [B,55,3,3]. World frame, batched, no autograd; a sample's cost never rises (rejected steps are undone).

    A local increment δ of joint k (R_k ← R_k·exp(δ)) turns everything below k about the world axis G_k·δ through
    the joint, so the Jacobian columns are (G_k e_i) × (x − p_k) for the wrist and elbow positions x. Only the
    chain pelvis → spine1–3 → collar → shoulder → elbow → wrist is posed.
    """
    cfg = cfg or CorrectionConfig()
    chain = torch.as_tensor((0, *SPINE_JOINTS, *ARM_CHAIN[hand]))  # ... collar, shoulder, elbow, wrist
    n = len(rotmats)
    rest = skin.rest_joints(betas, torch.zeros(n, dtype=torch.long))[:, chain]
    rel = torch.cat([torch.zeros_like(rest[:, :1]), rest[:, 1:] - rest[:, :-1]], dim=1)
    root = rest[:, 0] + transl
    k3 = 3 * (len(chain) - 2)
    prior = torch.tensor([cfg.spine_prior] * 3 * len(SPINE_JOINTS) + [cfg.arm_prior] * 3 * 3, dtype=rotmats.dtype)
    args = (rel, root, targets, directions, cfg.direction_weight)
    local = rotmats[:, chain].clone()
    acc = torch.zeros(n, k3, dtype=local.dtype)  # accumulated increments (the prior's argument)
    r, jac = _reach_residuals(local, *args)
    cost = (r * r).sum(1)
    mu = torch.full((n, 1), cfg.damping, dtype=local.dtype)
    eye = torch.eye(k3, dtype=local.dtype)
    wrist_tol2 = cfg.tolerance_m ** 2
    dir_tol = cfg.direction_weight * 2 * math.sin(math.radians(cfg.tolerance_deg) / 2)  # chord of that angle
    for _ in range(cfg.steps):
        if bool(((r[:, :3] ** 2).sum(1) < wrist_tol2).all() and (r[:, 3:].norm(dim=1) < dir_tol).all()):
            break
        jt = jac.transpose(1, 2)
        lhs = jt @ jac + torch.diag_embed(prior.expand(n, -1)) + mu[:, :, None] * eye
        rhs = -(jt @ r[..., None])[..., 0] - prior * acc
        delta = torch.linalg.solve(lhs, rhs).reshape(n, -1, 3)
        norm = delta.norm(dim=-1, keepdim=True)
        delta = delta * (cfg.max_step_rad / norm.clamp_min(cfg.max_step_rad))
        cand = local.clone()
        cand[:, 1:-1] = local[:, 1:-1] @ rotations.axis_angle_to_matrix(delta)
        cand_acc = acc + delta.reshape(n, -1)
        r2, jac2 = _reach_residuals(cand, *args)
        cost2 = (r2 * r2).sum(1) + (prior * cand_acc * cand_acc).sum(1)
        ok = cost2 < cost
        local = torch.where(ok[:, None, None, None], cand, local)
        acc = torch.where(ok[:, None], cand_acc, acc)
        r = torch.where(ok[:, None], r2, r)
        jac = torch.where(ok[:, None, None], jac2, jac)
        cost = torch.where(ok, cost2, cost)
        mu = torch.where(ok[:, None], mu * 0.3, mu * 10.0)
    out = rotmats.clone()
    out[:, chain] = local
    return out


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
    z: np.ndarray  # [N,8] latent samples
    corrected: bool = True
    timing_ms: dict[str, float] = field(default_factory=dict)

    @property
    def direction_error_deg(self) -> np.ndarray:
        cos = np.clip((self.arm_direction * self.requested_direction).sum(1), -1.0, 1.0)
        return np.degrees(np.arccos(cos))


def body_skinner(body) -> tuple[SubsetSkinner, bool]:
    """The skinner of all of ``body``'s vertices (built once per body), and whether skinning without pose
    correctives is exact for it (the stand-in's correctives are all zero)."""

    def build() -> tuple[SubsetSkinner, bool]:
        nv = body.model.v_template.shape[0]
        posedirs = getattr(body.model, "posedirs", None)
        return SubsetSkinner([body.model], np.arange(nv)), posedirs is None or not bool(posedirs.abs().max() > 0)

    return once_per(body, "body-skinner", build)


def body_model_id(bodies, gender: str) -> str:
    """The SMPL-X asset of ``gender``: the official one when the deployment has it, else the stand-in."""
    if gender not in GENDERS:
        raise CoreError(f"gender must be one of {', '.join(GENDERS)}", field="gender", code="invalid_gender")
    for prefix in ("official", "standin"):
        if f"{prefix}-smplx-{gender}" in bodies.assets:
            return f"{prefix}-smplx-{gender}"
    raise CoreError(f"no SMPL-X body of gender {gender!r} in this deployment", field="gender",
                    code="invalid_gender")


def reaching_bodies(bundle, targets, approach, hand: str, *, gender: str = "neutral", betas=None,
                    num_samples: int = 1, seed: int = 0, correct: bool = True,
                    correction: CorrectionConfig | None = None) -> ReachResult:
    """SMPL-X bodies whose ``hand`` ('right'|'left') wrist reaches each world target [N,3] with the arm along the
    matching approach direction [N,3] (unit wrist→elbow, pointing where the hand comes from), seeded.

    Each (target, approach) row is sampled ``num_samples`` times (rows i·num_samples … of the result). CReach
    (``bundle.network('creach')``) proposes the body in its canonical frame, the placement of research notes §1.6
    moves it to the world, then, with ``correct``, the lowest vertex is put on the floor, damped Gauss-Newton steps
    on the spine and the reaching arm (:func:`correct_reach`) put the wrist on the target and the arm along the
    direction, and the floor is snapped again (exactly, on the full mesh). ``betas`` [10] or [N,10] (default 0).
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
            transl_t[:, 2] -= _lowest_z(full, rot32, betas_t, g0, transl_t)
            rot32 = correct_reach(full, rot32, transl_t, betas_t, torch.as_tensor(targets, dtype=dtype),
                                  torch.as_tensor(unit, dtype=dtype), hand, correction)
        t3 = time.perf_counter()
        params = {k: v.numpy().astype(np.float64) for k, v in creach.split_fullpose(rot32).items()}
        params["transl"] = transl_t.numpy().astype(np.float64)
        params["betas"] = np.array(b, dtype=np.float64)
        params["expression"] = np.zeros((n, 10))
        if exact:  # joints from the kinematic chain, heights of every vertex: exact, and cheaper
            _, pos, _ = full.fk(rot32, betas_t, g0)
            joints = (pos + transl_t[:, None]).double().numpy()
            verts_z = _lowest_z(full, rot32, betas_t, g0, transl_t).double().numpy()
        else:
            posed = body(**{k: torch.as_tensor(v, dtype=body.dtype) for k, v in params.items()})
            verts_z = posed.vertices[..., 2].min(1).values.double().numpy()
            joints = posed.joints[:, :creach.N_JOINTS].double().numpy()
    if correct:
        params["transl"][:, 2] -= verts_z
        joints[..., 2] -= verts_z[:, None]
        verts_z = np.zeros_like(verts_z)
    wrist = joints[:, WRIST[hand]]
    arm = joints[:, ELBOW[hand]] - wrist
    arm /= np.linalg.norm(arm, axis=1, keepdims=True) + 1e-12
    t4 = time.perf_counter()
    ms = 1000.0
    return ReachResult(params=params, gender=gender, body_model=asset_id, hand=hand, arm_direction=arm,
                       requested_direction=unit, targets=targets, wrist_error_m=np.linalg.norm(wrist - targets, axis=1),
                       lowest_z_m=verts_z, z=out["z"].numpy(), corrected=correct,
                       timing_ms={"setup": (t1 - t0) * ms, "network": (t2 - t1) * ms, "correction": (t3 - t2) * ms,
                                  "measure": (t4 - t3) * ms, "total": (t4 - t0) * ms})
