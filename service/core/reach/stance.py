"""The stance step of the reach correction: a body whose centre of mass does not lie well inside its base of support
is steadied by Levenberg–Marquardt steps on its pelvis, legs, spine and reaching arm and its translation, with the
feet held where they stand and the wrist held on its target along its direction, until the centre of mass's floor
projection lies ``margin_m`` inside the base of support (it bends its knees and sits back instead of folding over)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError

from service.core import rotations
from service.core.bodies.joints import ARM_CHAIN
from service.core.bodies.kinematics import SubsetSkinner, subtrees
from service.core.bodies.mass import JointMasses
from service.core.least_squares import levenberg_marquardt
from service.core.reach.correction import SPINE_JOINTS

PELVIS = 0
LEG_JOINTS = (1, 2, 4, 5, 7, 8)  # hips, knees, ankles
SOLE_M = 0.01  # a leg's vertices this close to its lowest one are its sole
FREE_HAND_CLEARANCE_M = 0.2  # the other wrist is kept this high, its hand off the floor
SUPPORT_M = 0.02  # vertices this close to the floor make the base of support (DESIGN §7)


@dataclass(frozen=True)
class StanceConfig:
    """Levenberg–Marquardt of the stance step (see :func:`steady_stance`)."""

    steps: int = 25
    margin_m: float = 0.04  # the centre of mass is brought this far inside the base of support
    balance_weight: float = 10.0  # residual per metre it lies short of that
    wrist_weight: float = 3.0  # residual per metre the wrist lies off its target
    feet_weight: float = 2.0  # residual per metre a foot joint lies off its place on the floor
    free_hand_weight: float = 1.0  # residual per metre the other wrist lies below ``FREE_HAND_CLEARANCE_M``
    direction_weight: float = 1.5  # residual of the unit arm-direction error
    pelvis_prior: float = 1e-3  # cost per rad² of turning a joint away from the corrected pose ...
    leg_prior: float = 1e-3
    spine_prior: float = 3e-3
    arm_prior: float = 1e-4
    transl_prior: float = 1e-4  # ... and per m² of moving the body
    damping: float = 1e-4
    max_step: float = 0.3  # rad per joint, m for the translation


@dataclass
class SoleAnchors:
    """Points of each body's soles [B, A]: the joint each moves with, its offset in that joint's frame [B, A, 3] and
    where it must stay [B, A, 3] (world)."""

    joint: torch.Tensor
    offset: torch.Tensor
    target: torch.Tensor


STANCE = StanceConfig()


def sole_anchors(verts: torch.Tensor, transl: torch.Tensor, g_rot: torch.Tensor, pos: torch.Tensor,
                 weights: torch.Tensor, legs: tuple[np.ndarray, np.ndarray]) -> SoleAnchors:
    """Four points of each leg's sole (its vertices within ``SOLE_M`` of its lowest one that lie furthest along ±x
    and ±y) of posed bodies (world vertices [B, V, 3], translation [B, 3], :meth:`SubsetSkinner.fk`'s global
    rotations and joints), each held where it is but lowered by its leg's height above the floor."""
    joint, offset, target = [], [], []
    link = weights.argmax(1)
    for ids in legs:
        ids = torch.as_tensor(ids)
        v = verts[:, ids]  # [B, L, 3]
        lowest = v[..., 2].min(1, keepdim=True).values
        far = torch.where((v[..., 2] <= lowest + SOLE_M)[..., None], v[..., :2], torch.nan)
        picks = torch.stack([far[..., 0].nan_to_num(torch.inf).argmin(1), far[..., 0].nan_to_num(-torch.inf).argmax(1),
                             far[..., 1].nan_to_num(torch.inf).argmin(1), far[..., 1].nan_to_num(-torch.inf).argmax(1)],
                            1)  # [B, 4]
        rows = torch.arange(len(v))[:, None]
        pts = v[rows, picks]
        j = link[ids[picks]]
        joint.append(j)
        offset.append((g_rot[rows, j].transpose(-1, -2) @ (pts - transl[:, None] - pos[rows, j])[..., None])[..., 0])
        target.append(pts - torch.cat([torch.zeros_like(pts[..., :2]), lowest[..., None].expand(-1, 4, 1)], -1))
    return SoleAnchors(torch.cat(joint, 1), torch.cat(offset, 1), torch.cat(target, 1))


def support_edges(vertices: np.ndarray, near_m: float = SUPPORT_M) -> np.ndarray:
    """The edges of each body's base of support as half-planes [B, E, 3] (outward unit normal x, y and offset b;
    n·q + b ≤ 0 inside), padded with inactive rows (0, 0, −1); a body without one gets only those."""
    rows = []
    for v in np.asarray(vertices, dtype=np.float64):
        pts = v[v[:, 2] <= v[:, 2].min() + near_m, :2]
        try:
            rows.append(ConvexHull(pts).equations if len(pts) >= 3 else np.zeros((0, 3)))
        except QhullError:
            rows.append(np.zeros((0, 3)))
    out = np.tile(np.array([0.0, 0.0, -1.0]), (len(rows), max([len(r) for r in rows] + [1]), 1))
    for i, r in enumerate(rows):
        out[i, :len(r)] = r
    return out


class StanceProblem:
    """The stance step's least-squares problem for bodies [B] (local rotations [B, 55, 3, 3], translation [B, 3]):
    residuals of the wrist on ``targets`` [B, 3], the arm along ``directions`` [B, 3], the soles where ``soles``
    holds them, the other hand off the floor and the centre of mass ``margin_m`` inside the base of support
    ``edges`` (:func:`support_edges`), with their Jacobian in the increments of the posed joints' local rotations
    (axis-angle) and of the translation."""

    def __init__(self, skin: SubsetSkinner, masses: JointMasses, rotmats: torch.Tensor, transl: torch.Tensor,
                 betas: torch.Tensor, gender: torch.Tensor, edges: torch.Tensor, soles: SoleAnchors,
                 targets: torch.Tensor, directions: torch.Tensor, hand: str, cfg: StanceConfig) -> None:
        collar, shoulder, elbow, wrist = ARM_CHAIN[hand]
        other = ARM_CHAIN["left" if hand == "right" else "right"]
        self.joints = (PELVIS, *LEG_JOINTS, *SPINE_JOINTS, collar, shoulder, elbow, *other[:3])
        self.points = (wrist, elbow, other[3])
        self.skin, self.masses, self.rotmats, self.transl = skin, masses, rotmats, transl
        self.edges, self.soles, self.targets, self.directions, self.cfg = edges, soles, targets, directions, cfg
        n, k = len(rotmats), len(self.joints)
        below = subtrees(skin.parents.tolist())
        self.subtree = torch.zeros(k, rotmats.shape[1], dtype=rotmats.dtype)
        for i, j in enumerate(self.joints):
            self.subtree[i, below[j]] = 1.0
        point_joint = torch.cat([torch.tensor(self.points).expand(n, 3), soles.joint], 1)  # [B, P]
        self.inside = self.subtree[:, point_joint].permute(1, 0, 2)  # [B, K, P]: the point moves with the joint
        self.var = torch.as_tensor(self.joints)
        self.rest = skin.rest_joints(betas, gender)
        per_joint = ([cfg.pelvis_prior] + [cfg.leg_prior] * len(LEG_JOINTS) + [cfg.spine_prior] * len(SPINE_JOINTS)
                     + [cfg.arm_prior] * 6)
        self.prior = torch.tensor([p for p in per_joint for _ in range(3)] + [cfg.transl_prior] * 3,
                                  dtype=rotmats.dtype)

    def initial(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The state: the posed joints' local rotations [B, K, 3, 3] and the translation's shift [B, 3]."""
        return self.rotmats[:, self.var].clone(), torch.zeros_like(self.transl)

    def pose(self, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """All local rotations [B, 55, 3, 3] and the translation [B, 3] of a state."""
        out = self.rotmats.clone()
        out[:, self.var] = state[0]
        return out, self.transl + state[1]

    def apply(self, state: tuple[torch.Tensor, ...], delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The state moved by increments [B, 3K + 3] (R_k ← R_k·exp(δ_k), then the translation)."""
        local, shift = state
        k = len(self.joints)
        step = delta[:, :3 * k].reshape(len(local), k, 3)
        return local @ rotations.axis_angle_to_matrix(step), shift + delta[:, 3 * k:]

    def residuals(self, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """Residuals [B, R] and their Jacobian [B, R, 3K + 3]. A local increment δ of joint k turns everything below
        k about the world axis G_k·δ through p_k: a point x moves by (G_k e_i) × (x − p_k), the centre of mass by
        (G_k e_i) × Σ_{j below k} (m_j·p_j + G_j·D_j − m_j·p_k)."""
        cfg, soles, var = self.cfg, self.soles, self.var
        rot, t = self.pose(state)
        n, k, a = len(rot), len(self.joints), soles.joint.shape[1]
        rows = torch.arange(n)[:, None]
        g_rot, pos = self.skin.tree.chain(rot, self.rest)
        sole = pos[rows, soles.joint] + (g_rot[rows, soles.joint] @ soles.offset[..., None])[..., 0]
        x = torch.cat([pos[:, list(self.points)], sole], 1)  # [B, P, 3], without the translation
        w, e = x[:, 0], x[:, 1]
        com = self.masses.centre(g_rot, pos)
        arm = e - w
        length = arm.norm(dim=-1, keepdim=True)
        d = arm / length
        normals, offsets = self.edges[..., :2], self.edges[..., 2]
        short = (normals * (com[:, None, :2] + t[:, None, :2])).sum(-1) + offsets + cfg.margin_m
        active = (short > 0).to(rot.dtype)
        low = (x[:, 2, 2] + t[:, 2] < FREE_HAND_CLEARANCE_M).to(rot.dtype)[:, None, None]
        r = torch.cat([cfg.wrist_weight * (w + t - self.targets), cfg.direction_weight * (d - self.directions),
                       cfg.feet_weight * (sole + t[:, None] - soles.target).reshape(n, -1),
                       cfg.free_hand_weight * torch.relu(FREE_HAND_CLEARANCE_M - x[:, 2, 2:] - t[:, 2:]),
                       cfg.balance_weight * short * active], dim=1)
        axes = g_rot[:, var].transpose(-1, -2)  # [B, K, 3 (axis i), 3]: the world axis of the local e_i
        piv = pos[:, var]
        dx = torch.linalg.cross(axes[:, :, :, None, :], (x[:, None, None] - piv[:, :, None, None]), dim=-1)
        dx = dx * self.inside[:, :, None, :, None]  # [B, K, 3, P, 3]
        lever = torch.einsum("kj,bjc->bkc", self.subtree, self.masses.moments(g_rot, pos)) \
            - torch.einsum("kj,bj->bk", self.subtree, self.masses.mass)[..., None] * piv
        dcom = torch.linalg.cross(axes, lever[:, :, None], dim=-1)  # [B, K, 3, 3]
        proj = torch.eye(3, dtype=rot.dtype) - d[:, :, None] * d[:, None, :]
        dd = torch.einsum("bij,bkaj->bkai", proj, dx[:, :, :, 1] - dx[:, :, :, 0]) / length[:, None, None]
        eye3 = torch.eye(3, dtype=rot.dtype).expand(n, 3, 3)

        def cols(t: torch.Tensor) -> torch.Tensor:  # [B, K, 3, R] → [B, R, 3K]
            return t.reshape(n, 3 * k, -1).transpose(1, 2)

        j_wrist = cfg.wrist_weight * torch.cat([cols(dx[:, :, :, 0]), eye3], 2)
        j_dir = torch.cat([cfg.direction_weight * cols(dd), torch.zeros(n, 3, 3, dtype=rot.dtype)], 2)
        j_soles = cfg.feet_weight * torch.cat([cols(dx[:, :, :, 3:].reshape(n, k, 3, -1)), eye3.repeat(1, a, 1)], 2)
        j_free = -cfg.free_hand_weight * low * torch.cat([cols(dx[:, :, :, 2, 2:]), eye3[:, 2:]], 2)
        n3 = torch.cat([normals, torch.zeros_like(normals[..., :1])], -1)  # [B, E, 3]
        j_bal = torch.cat([torch.einsum("bec,bkac->beka", n3, dcom).reshape(n, -1, 3 * k), n3], 2)
        j_bal = cfg.balance_weight * active[..., None] * j_bal
        return r, torch.cat([j_wrist, j_dir, j_soles, j_free, j_bal], 1)

    def done(self, r: torch.Tensor) -> bool:
        """Every body balanced, its wrist within 1 mm and its arm within 0.1° of their targets."""
        cfg = self.cfg
        dir_tol = cfg.direction_weight * 2 * math.sin(math.radians(0.1) / 2)
        return bool((r[:, -self.edges.shape[1]:] <= 0).all() and (r[:, :3].norm(dim=1) < cfg.wrist_weight * 1e-3).all()
                    and (r[:, 3:6].norm(dim=1) < dir_tol).all())


def steady_stance(problem: StanceProblem) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve the stance problem by Levenberg–Marquardt: the new local rotations [B, 55, 3, 3] and translation [B, 3].
    Batched, no autograd; a sample's cost never rises."""
    cfg = problem.cfg
    state = levenberg_marquardt(problem.residuals, problem.apply, problem.initial(), problem.prior, steps=cfg.steps,
                                damping=cfg.damping, max_block=cfg.max_step, done=problem.done)
    return problem.pose(state)


def steady(skin: SubsetSkinner, vertex_mass: torch.Tensor, legs: tuple[np.ndarray, np.ndarray], rotmats: torch.Tensor,
           transl: torch.Tensor, betas: torch.Tensor, gender: torch.Tensor, targets: torch.Tensor,
           directions: torch.Tensor, hand: str, cfg: StanceConfig | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`steady_stance` for the bodies (posed by ``skin``, every vertex; masses ``vertex_mass`` [V]; ``legs``:
    the left and right leg's vertex ids) whose centre of mass lies less than ``margin_m`` inside their base of
    support, each foot held where it stands but lowered onto the floor (its leg's lowest vertex at z = 0); the others
    are returned as they are."""
    cfg = cfg or StanceConfig()
    g_rot, pos, rest = skin.fk(rotmats, betas, gender)
    verts = skin.skin(g_rot, pos, rest, betas, gender) + transl[:, None]
    masses = JointMasses.of(vertex_mass, skin.weights, skin.rest_vertices(betas, gender), rest)
    com = (masses.centre(g_rot, pos) + transl).double().numpy()
    edges = support_edges(verts.double().numpy())
    margin = -(np.einsum("bec,bc->be", edges[..., :2], com[:, :2]) + edges[..., 2]).max(1)
    margin[(edges[..., :2] == 0).all((1, 2))] = -np.inf  # no base of support
    sel = torch.as_tensor(np.flatnonzero(margin < cfg.margin_m))
    if len(sel) == 0:
        return rotmats, transl
    sub = JointMasses(masses.mass[sel], masses.moment[sel])
    soles = sole_anchors(verts[sel], transl[sel], g_rot[sel], pos[sel], skin.weights, legs)
    problem = StanceProblem(skin, sub, rotmats[sel], transl[sel], betas[sel], gender[sel],
                            torch.as_tensor(edges[sel.numpy()], dtype=rotmats.dtype), soles, targets[sel],
                            directions[sel], hand, cfg)
    rot_s, transl_s = steady_stance(problem)
    rotmats, transl = rotmats.clone(), transl.clone()
    rotmats[sel], transl[sel] = rot_s, transl_s
    return rotmats, transl
