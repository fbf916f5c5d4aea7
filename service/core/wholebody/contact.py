"""The hand-contact stage: Levenberg–Marquardt over the grasping hand's fingers, wrist, elbow and shoulder against
the object's exact signed distance, framed by discrete snaps."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from service.core.bodies.joints import ARM_CHAIN
from service.core.bodies.subset import SubsetSmplx
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle, unwrap_axis_angle
from service.core.wholebody.hand_chain import HandChain
from service.core.wholebody.hand_snap import COARSE_SNAP, FINAL_SNAP, PRE_SNAP, HandSnapConfig, snap_hand
from service.core.wholebody.index_sets import BodyIndexSets
from service.core.wholebody.poser import Poser
from service.core.wholebody.profiles import Profile

Progress = Callable[[str, int, int], None]


CONTACT_DTYPE = torch.float32  # the contact stage solves in this precision


@dataclass(frozen=True)
class ContactConfig:
    """Residuals, weights and schedule of the contact stage. Residuals are in millimetres (distances) and
    radians (pose changes); the objective is Σ weight·residual² per sample."""

    pen_margin_mm: float = 0.7  # every vertex deeper than this is pushed out (penetration counts from 1 mm)
    pen_soft_mm: float = 0.25  # the push sets in smoothly: s·softplus((−d − margin)/s), so the linear model
    # of each step sees the vertices about to go in
    w_pen: float = 30.0
    attract_target_mm: float = -0.3  # candidates are pulled until they are this deep (contact counts to −1 mm)
    attract_sigma_mm: float = 2.0  # the pull σ·(1 − exp(−gap/σ)) fades for vertices far from the surface
    attract_radius_mm: float = 15.0  # palm-side vertices within this of the surface are candidates
    closing_radius_mm: float = 30.0  # ... this far for a finger that touches nothing yet (it curls until it does)
    w_attract: float = 1.0
    release_at: tuple[int, ...] = ()  # at these iterations (e.g. (3, 12)) a finger still in the object (or the
    # receptacle) is opened: its joint angles scaled by 1 − r, r the least of ``release_steps`` that takes the most
    # out. Off by default: the snap at the end opens stuck fingers and keeps more contact
    release_steps: tuple[float, ...] = (0.05, 0.1, 0.2, 0.35, 0.5)
    w_receptacle: float = 30.0
    w_fingers: float = 300.0  # per squared radian of finger-joint change from the stage-2 pose
    w_wrist: float = 300.0
    w_arm: float = 3000.0  # shoulder and elbow (they move the wrist)
    max_move_mm: float = 2.0  # bound on any vertex's motion per iteration (where the linearisation holds)
    damping: float = 1e-2  # initial Levenberg–Marquardt damping (relative to the normal matrix's diagonal)
    cleanup: int = 3  # last iterations: push out only, hold the vertices already in contact
    cleanup_margin_mm: float = 0.6
    cleanup_pen_factor: float = 30.0  # the push is this much stronger in the clean-up
    cleanup_band_mm: float = 1.0
    snap: HandSnapConfig | None = field(default_factory=lambda: FINAL_SNAP)  # the discrete settle at the end
    coarse: tuple[HandSnapConfig, ...] = field(default_factory=lambda: COARSE_SNAP)  # snaps before ``snap`` (only
    # with it) that also reward vertices a few mm outside: fingers opened by the earlier snap close again
    pre_snap: HandSnapConfig | None = field(default_factory=lambda: PRE_SNAP)  # a snap before the Levenberg–Marquardt
    # steps: opens locked fingers and moves a stuck hand out, so that the steps start from a free hand


CONTACT = ContactConfig()


def contact_stage(poser: Poser, params: dict[str, torch.Tensor], sets: BodyIndexSets, object_field, side: str,
                  profile: Profile, *, progress: Progress | None = None, receptacle_field=None,
                  config: ContactConfig | None = None, trace: list | None = None
                  ) -> tuple[dict[str, torch.Tensor], int]:
    """Settle the grasping hand on the object by Levenberg–Marquardt over its 15 finger joints, wrist, elbow and
    shoulder (the last two move the wrist), against the object's signed distance ``object_field(points [..., 3])``
    (differentiable in the points, e.g. an :class:`ObjectSurface`; its ``calibrate(points)``, if any, is called
    at the start of the clean-up so the last steps see the distances the metrics use).

    Residuals (``ContactConfig``; mm and rad): every hand vertex deeper than ``pen_margin_mm`` (soft onset) is
    pushed out; palm-side vertices within ``attract_radius_mm`` (``closing_radius_mm`` for a finger touching
    nothing) are pulled to ``attract_target_mm`` inside by σ·(1 − exp(−gap/σ)), which fades for far vertices so
    they do not drag the hand; vertices in the receptacle are pushed out of it; each joint's rotation from its
    stage-2 value (geodesic) is a prior. Each iteration solves the damped Gauss–Newton system with the analytic
    Jacobian of :class:`HandChain` in a trust region (no vertex moves more than ``max_move_mm``), keeps the step
    only if the cost fell, and adapts the damping to the ratio of actual to predicted decrease. At
    ``release_at`` (off by default) a finger still inside the object or the receptacle is opened
    (``release_steps``), because most of the penetration left after stage 2 is *locked*: a finger over a mug's rim
    or a glass's 2.5–5 mm wall, its vertices inside on both faces, the exact gradients opposite and cancelling, so
    no local step brings them out (a pure push of 40 iterations leaves 1.4 % of the vertices 1–2 mm deep). The
    last ``cleanup`` iterations only push out (30× stronger) and hold what touches. Then ``snap`` (a
    :class:`HandSnapConfig`; None: off) runs :func:`snap_hand`, which opens locked fingers as far as it pays and
    curls the others onto the surface, scored on the metrics' distances. By default three snaps frame the
    steps: ``pre_snap`` (one round, ≥ 1 mm weighing −8, moves out along the object's normal of 1–4 mm) frees
    locked fingers and a stuck hand first, so that the steps start from a free hand; after them the ``coarse``
    rounds (+1 up to 4, then 2 mm outside, −5.5) close the fingers the first snap opened, and ``snap`` (two
    rounds, −6.5, normal moves of 0.5–1 mm) settles them on the ±1 mm band.

    Measured on the 12 results of ``eval wholebody --configs 6 --samples 2`` (the shipped networks, the guides of
    208b5b9), all from the same stage-2 bodies (contact 0.141, penetration 2.01 %): this stage with neither release
    nor snap 0.124 / 1.42 %; with the release (by at most 0.5 at iterations 3 and 12) and no snap 0.066 / 0.58 %;
    release then snap 0.083 / 0.41 %; no release then the snap (the default) 0.110 / 0.59 % (≥ 1 mm weighing −6:
    0.116 / 0.70 %, −7: 0.111 / 0.60 %, −10: 0.100 / 0.50 %); the snap costs ≈0.2 s CPU per sample on top of the 24
    iterations' ≈0.3 s. Tried and not kept (each on about the same contact-per-penetration line, or below it): a
    push-out clean-up after the snap (at −10: 0.089 / 0.52 %), shifts along the object's normal, wrist turns,
    finger spreads, whole-finger scalings, sideways palm shifts, three or more rounds, fewer LM iterations. On the
    12-spot set (other object instances) the release alone gives 0.065 / 0.88 %, the snap 0.094 / 0.72 % (−10:
    0.085 / 0.63 %). With 7cc3ca7's guides (stage 2: 0.152 / 2.60 %) the full eval gives 0.062 / 0.55 % at
    2.19 s per sample for the release, 0.095 / 0.51 % at 2.42 s for the snap. Body–receptacle penetration stays
    0.1 % and every hand touches. Letting the hand in instead (push weight 1, no clean-up, no snap) gives 0.146 /
    3.8 %, and 0.19 at 6.4 %: contact 0.3 is out of reach at penetration ≤ 0.7 % with these guides and this rigid
    hand.

    The three snaps, measured on stage-2 bodies kept from c51363d's ``eval wholebody --configs 6 --samples 2``
    (set A, stage 2: 0.152 / 2.63 %) and, as a check set not tuned on, spots 6–11 of the 12-spot set at seed 1
    (set B, 0.104 / 2.00 %), contact / hand–object penetration: the single snap at −8 A 0.088 / 0.50 %,
    B 0.051 / 0.27 % (at −6: 0.103 / 0.69 %, 0.059 / 0.37 %); equal scores keeping the pose 0.091 / 0.50 %,
    0.054 / 0.28 %; snap, steps, two coarse rounds and the snap (all at −6 after the first) 0.099 / 0.47 %,
    0.067 / 0.33 %; with the first snap's normal moves 0.098 / 0.38 %, 0.068 / 0.31 %; at −4.5 coarse, −5.5 last
    (and those normal moves) 0.114 / 0.59 %, 0.070 / 0.34 %, body–receptacle 0.08 / 0.19 % as before, for
    ≈0.3 s more per sample (five snap rounds, ≈0.45 s, instead of two). In the full pipeline (9fb652c's guides,
    ``--profile fast``) that setting gave 0.106 / 0.50 % at seed 0 but 0.125 / 0.77 % at seed 1 (other yaws;
    the single snap: 0.092 / 0.51 %, 0.088 / 0.54 %), so the default weighs −5.5 coarse, −6.5 last: 0.101 /
    0.43 % and 0.116 / 0.58 % (one coarse round to 3 mm instead: 0.094 / 0.37 %, 0.107 / 0.49 %). Tried and not
    kept (on the same contact-per-penetration line or below it, on sets A and B): the levels distal first, fixed
    angle steps instead of scales, fewer scales or scoring only vertices within 5 mm (≈0.1 s faster, 0.01–0.015
    less contact), 16 or 12 iterations, a weaker push (``w_pen`` 10), more attraction, a weaker finger prior, no
    iterations at all (0.098 / 0.62 %), three rounds in the last snap.
    """
    c = config or CONTACT
    n = params["transl"].shape[0]
    dtype = CONTACT_DTYPE
    out_dtype = params["transl"].dtype
    hand_key = f"{side}_hand_pose"
    model = poser.hand_model or SubsetSmplx(poser.body, sets.hand, betas=poser.betas, expression=poser.expression,
                                            batch=n)
    model = copy.deepcopy(model).to(dtype)
    params = {k: v.to(dtype) for k, v in params.items()}
    chain = HandChain(model, side)
    _, sh, el, wr = ARM_CHAIN[side]
    kk = len(chain.joints)

    def get_theta(p: dict[str, torch.Tensor]) -> torch.Tensor:  # [N, K, 3]
        bp = p["body_pose"].reshape(n, 21, 3)
        return torch.cat([bp[:, [sh - 1, el - 1, wr - 1]], p[hand_key].reshape(n, 15, 3)], 1)

    def set_theta(p: dict[str, torch.Tensor], th: torch.Tensor) -> dict[str, torch.Tensor]:
        bp = p["body_pose"].reshape(n, 21, 3).clone()
        bp[:, [sh - 1, el - 1, wr - 1]] = th[:, :3]
        return {**p, "body_pose": bp.reshape(n, 63), hand_key: th[:, 3:].reshape(n, 45)}

    if c.pre_snap is not None:
        params = snap_hand(model, params, sets, side, object_field, c.pre_snap, receptacle_field=receptacle_field)
    theta0 = get_theta(params).clone()
    r0_t = axis_angle_to_matrix(theta0).transpose(-1, -2)
    prior_w = torch.cat([torch.full((3,), c.w_arm), torch.full((3,), c.w_arm), torch.full((3,), c.w_wrist),
                         torch.full((45,), c.w_fingers)]).to(dtype)  # [3K]
    h = model.shaped.shape[1]
    palm_side = torch.zeros(h, dtype=torch.bool)
    palm_side[torch.as_tensor(sets.contact, dtype=torch.long)] = True
    finger = torch.as_tensor(sets.finger if len(sets.finger) == h else np.full(h, -1), dtype=torch.long)
    finger_masks = torch.stack([finger == k for k in range(5)])  # [5, H]
    calibrate = getattr(object_field, "calibrate", None)
    total = profile.contact_iterations
    cleanup = min(c.cleanup, max(total - 1, 0))
    n_pull = total - cleanup

    def distances(v: torch.Tensor):
        x = v.detach().float().requires_grad_(True)
        d = object_field(x)
        (g,) = torch.autograd.grad(d.sum(), x)
        out = {"d": 1000.0 * d.detach().to(dtype), "gd": g.to(dtype)}
        if receptacle_field is not None:
            y = v.detach().float().requires_grad_(True)
            r = receptacle_field(y)
            (gr,) = torch.autograd.grad(r.sum(), y)
            out.update(r=1000.0 * r.detach().to(dtype), gr=gr.to(dtype))
        return out

    def residuals(dist: dict, pull: torch.Tensor, margin: float, th: torch.Tensor, w_pen: float):
        """Per-vertex residuals and their derivative with respect to the signed distance; the prior's."""
        d = dist["d"]
        z = (-d - margin) / c.pen_soft_mm
        pen = c.pen_soft_mm * torch.nn.functional.softplus(z)
        dpen = -torch.sigmoid(z)
        gap = torch.relu(d - c.attract_target_mm)
        e = torch.exp(-gap / c.attract_sigma_mm)
        att = pull * c.attract_sigma_mm * (1.0 - e)
        res = {"pen": (pen, dpen, w_pen), "att": (att, pull * e * (gap > 0).to(d.dtype), c.w_attract)}
        if "r" in dist:
            rp = torch.relu(-dist["r"])
            res["rec"] = (rp, -(rp > 0).to(d.dtype), c.w_receptacle)
        prior = matrix_to_axis_angle(r0_t @ axis_angle_to_matrix(th)).reshape(n, -1)  # R = R₀·exp(prior)
        cost = sum(w * (r ** 2).sum(1) for r, _, w in res.values()) + (prior_w * prior ** 2).sum(1)
        return res, prior, cost

    def select(dist: dict, cleaning: bool) -> torch.Tensor:
        d = dist["d"]
        if cleaning:  # hold what touches, pull nothing new
            return (palm_side[None] & (d < c.cleanup_band_mm)).to(d.dtype)
        touching = ((d <= 1.0)[:, None, :] & finger_masks[None]).any(-1)  # [N, 5]
        closing = (finger_masks[None] & ~touching[..., None]).any(1)  # vertices of fingers touching nothing
        radius = torch.where(closing, c.closing_radius_mm, c.attract_radius_mm)
        return (palm_side[None] & (d < radius)).to(d.dtype)

    def release_fingers(th: torch.Tensor) -> torch.Tensor:
        """Open each finger that is still in the object (joint angles scaled towards the flat hand) by the least
        of a few amounts that takes it out, to close again from outside."""

        def inside(dd: dict) -> torch.Tensor:  # [N, 5] vertices in the object (or the receptacle), per finger
            bad = dd["d"] <= -1.0
            if "r" in dd:
                bad = bad | (dd["r"] <= 0.0)
            return (bad[:, None, :] & finger_masks[None]).sum(-1)

        stuck = inside(dist)
        if not bool((stuck > 0).any()):
            return th
        best = stuck.clone()
        choice = torch.zeros(n, 5, dtype=dtype)
        for r in c.release_steps:
            scale = torch.where(stuck > 0, 1.0 - r, 1.0).to(dtype)  # [N, 5]
            tr = th.clone()
            tr[:, 3:] = tr[:, 3:] * scale.repeat_interleave(3, 1)[..., None]
            count = inside(distances(chain.pose(set_theta(params, tr), side)["vertices"]))
            better = (stuck > 0) & (count < best) & (best > 0)
            best = torch.where(better, count, best)
            choice = torch.where(better, torch.full_like(choice, r), choice)
        out = th.clone()
        out[:, 3:] = out[:, 3:] * (1.0 - choice).repeat_interleave(3, 1)[..., None]
        return out

    theta = theta0.clone()
    p_cur = set_theta(params, theta)
    state = chain.pose(p_cur, side)
    dist = distances(state["vertices"])
    lam = torch.full((n,), c.damping, dtype=dtype)
    probe = torch.arange(0, h, 3)  # the vertices whose motion the trust region bounds
    eye = torch.eye(3 * kk, dtype=dtype)
    it = -1
    pull = select(dist, False)
    for it in range(total):
        cleaning = it >= n_pull
        if it in c.release_at and not cleaning:
            theta = release_fingers(theta)
            state = chain.pose(set_theta(params, theta), side)
            dist = distances(state["vertices"])
            lam = torch.full((n,), c.damping, dtype=dtype)
        if cleaning and it == n_pull and calibrate is not None:
            calibrate(state["vertices"])
            dist = distances(state["vertices"])
        if not cleaning or it == n_pull:
            pull = select(dist, cleaning)
        margin = c.cleanup_margin_mm if cleaning else c.pen_margin_mm
        w_pen = c.w_pen * (c.cleanup_pen_factor if cleaning else 1.0)
        res, prior, cost = residuals(dist, pull, margin, theta, w_pen)
        # Gauss–Newton normal equations: J = ∂r/∂d · 1000·(u·∂v/∂δ) for each vertex residual, identity for the prior
        a_mat = torch.diag_embed(prior_w.expand(n, -1)).clone()
        g_vec = prior_w * prior
        for key, (r, dr, w) in res.items():
            rows = torch.nonzero((dr.abs() > 1e-6).any(0)).reshape(-1)  # vertices this term moves, any sample
            if len(rows) == 0:
                continue
            u = dist["gr" if key == "rec" else "gd"][:, rows]
            jac = 1000.0 * chain.jacobian(state, u, rows) * dr[:, rows, None]
            a_mat = a_mat + w * torch.einsum("bhi,bhj->bij", jac, jac)
            g_vec = g_vec + w * torch.einsum("bh,bhi->bi", r[:, rows], jac)
        diag = torch.diag_embed(torch.diagonal(a_mat, dim1=1, dim2=2))
        # a trust region: more damping until no vertex moves more than max_move (to first order:
        # Σ_k ω_k × (P_k − W_k·J_k), ω_k = R_k·δ_k); the damping that fits is where the next iteration starts
        lam_try = lam.clone()
        for _ in range(8):
            step = -torch.linalg.solve(a_mat + lam_try[:, None, None] * diag + 1e-9 * eye, g_vec[..., None])[..., 0]
            move = chain.motion(state, step.reshape(n, kk, 3), probe).norm(dim=-1).amax(1)
            too_far = move > c.max_move_mm
            if not bool(too_far.any()):
                break
            lam_try = torch.where(too_far, lam_try * 4.0, lam_try)
        step = step * torch.clamp(c.max_move_mm / move.clamp_min(1e-12), max=1.0)[:, None]
        lam = lam_try
        predicted = -(g_vec * step).sum(1) - 0.5 * (step[:, None] @ (a_mat @ step[..., None]))[:, 0, 0]
        step = step.reshape(n, kk, 3)
        th_new = unwrap_axis_angle(matrix_to_axis_angle(axis_angle_to_matrix(theta) @ axis_angle_to_matrix(step)),
                                   theta)
        p_new = set_theta(params, th_new)
        state_new = chain.pose(p_new, side)
        dist_new = distances(state_new["vertices"])
        _, _, cost_new = residuals(dist_new, pull, margin, th_new, w_pen)
        # gain ratio: the actual decrease over the one the quadratic model promised (its cost is Σw·r², its
        # gradient 2·g, its Hessian 2·A, so the promise is 2·predicted)
        gain = (cost - cost_new) / (2.0 * predicted).clamp_min(1e-12)
        better = cost_new < cost
        lam = torch.where(gain > 0.75, lam / 3.0, torch.where(gain < 0.25, lam * 2.0, lam)).clamp(1e-6, 1e4)
        lam = torch.where(better, lam, lam * 2.0).clamp(1e-6, 1e4)
        theta = torch.where(better[:, None, None], th_new, theta)
        for key in state:
            state[key] = torch.where(better.reshape(-1, *([1] * (state[key].dim() - 1))), state_new[key], state[key])
        for key in dist:
            dist[key] = torch.where(better.reshape(-1, *([1] * (dist[key].dim() - 1))), dist_new[key], dist[key])
        if trace is not None:
            trace.append({"it": it, "cost": torch.where(better, cost_new, cost).tolist(), "damping": lam.tolist(),
                          "contact": (dist["d"] <= 1.0).sum(1).tolist(), "pen": (dist["d"] <= -1.0).sum(1).tolist()})
        if progress is not None:
            progress("optimisation:contact", it + 1, total)
    params = set_theta(params, theta)
    if c.snap is not None:
        for snap in (*c.coarse, c.snap):
            params = snap_hand(model, params, sets, side, object_field, snap, receptacle_field=receptacle_field)
    return {k: v.detach().to(out_dtype) for k, v in params.items()}, it + 1
