"""The discrete hand snap: palm shifts and per-joint finger scalings, each kept where it scores best on the metrics'
own distances."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from service.core.bodies.joints import LEFT_HAND_JOINTS, RIGHT_HAND_JOINTS
from service.core.bodies.subset import SubsetSmplx
from service.core.grasp.snap import vertex_scores
from service.core.wholebody.arm import arm_translation, translate_hand
from service.core.wholebody.index_sets import BodyIndexSets
from service.core.wholebody.surface import Field


@dataclass(frozen=True)
class HandSnapConfig:
    """Candidates and scoring of :func:`snap_hand` (distances in mm). A vertex scores +1 in the metrics' contact
    band (−1, +1], −``w_deep`` at 1 mm or deeper, a further −``w_deeper`` past ``deeper_mm``, and −(1 + ``w_deep``)
    inside the receptacle; a candidate leaving a vertex past ``cap_mm`` loses to every one that does not. With
    ``reward_out_mm`` the +1 reaches that far outside (a coarse round: fingers a few mm off close in)."""

    rounds: int = 2
    scales: tuple[float, ...] = (0.5, 0.65, 0.8, 0.86, 0.91, 0.96, 1.0, 1.04, 1.09, 1.15, 1.25, 1.35, 1.5)
    shifts_mm: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)  # the whole hand along its palm direction
    w_deep: float = 8.0
    deeper_mm: float = 2.5
    w_deeper: float = 12.0
    cap_mm: float = 3.0
    reach_mm: float = 10.0  # a round scores only the vertices this close to the surface at its start
    reward_out_mm: float | None = None  # a vertex scores +1 up to this far outside (None: the band's 1 mm)
    normal_mm: tuple[float, ...] = ()  # also the whole hand along the object's outward normal at its deepest vertices
    prefer_still: bool = True  # on equal scores keep the candidate nearest to no change (else the first: the most
    # open scale, the most negative shift, even for a finger with nothing near)


# the contact stage's three snaps (docs/decisions/wholebody-snap-schedule.md): before its steps, frees locked
# fingers and a stuck hand; after them, closes the opened fingers (coarse) and settles them on the band (final)
CONTACT_PRE_SNAP = HandSnapConfig(rounds=1, normal_mm=(1.0, 2.0, 4.0))
CONTACT_COARSE_SNAP = (HandSnapConfig(rounds=1, reward_out_mm=4.0, w_deep=5.5),
               HandSnapConfig(rounds=1, reward_out_mm=2.0, w_deep=5.5))
CONTACT_FINAL_SNAP = HandSnapConfig(w_deep=6.5, normal_mm=(0.5, 1.0))


def _repeated(model: SubsetSmplx, k: int) -> SubsetSmplx:
    """The same subset model for a batch with each sample repeated ``k`` times (shares the weights)."""
    out = copy.copy(model)
    out._buffers = dict(model._buffers)
    out.shaped = model.shaped.repeat_interleave(k, 0)
    out.rest_joints = model.rest_joints.repeat_interleave(k, 0)
    out.batch = model.batch * k
    return out


def snap_hand(model: SubsetSmplx, params: dict[str, torch.Tensor], sets: BodyIndexSets, side: str,
              object_field: Field, config: HandSnapConfig, *, receptacle_field: Field | None = None
              ) -> dict[str, torch.Tensor]:
    """Settle the grasping hand by a discrete search scored as the metrics count (:class:`HandSnapConfig`).

    Each round: the whole hand shifted along its palm direction (shoulder, elbow and wrist turned so that the
    hand translates without turning, to first order), the best shift kept; then each depth level of the fingers
    (proximal, middle, distal): every finger's joint scaled by each of ``scales`` (< 1 opens, > 1 curls), all
    candidates posed in one batch, each joint keeping the scale that scores best over the vertices it moves.
    With ``normal_mm`` the shifts also include moves out along the object's mean normal at the hand's deepest
    vertices (a hand stuck sideways in the object, which no curl or palm shift frees). Equal scores keep the
    candidate nearest to no change (``prefer_still``). Distances are ``object_field.metric`` (the metrics' own
    signed distance within a few mm, numpy, m), else ``reference``, else the field itself."""
    c = config
    n = params["transl"].shape[0]
    hand_key = f"{side}_hand_pose"
    dist_fn = getattr(object_field, "metric", None) or getattr(object_field, "reference", None)
    if dist_fn is None:
        def dist_fn(x: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return object_field(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    models = {1: model}
    fresh = getattr(object_field, "fresh", None)
    normal_field = fresh() if fresh is not None else object_field  # its own lookups: the caller's stay as they are

    def forward(p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        k = p["transl"].shape[0] // n
        if k not in models:
            models[k] = _repeated(model, k)
        return models[k](**{key: v for key, v in p.items() if key not in ("betas", "expression")})

    def score(v: torch.Tensor, mask: np.ndarray) -> np.ndarray:
        """Scores [B, H] of vertices v [B, H, 3] where ``mask`` (0 elsewhere)."""
        out = np.zeros(mask.shape)
        if mask.any():
            pts = v.detach()[torch.as_tensor(mask)]
            sd = 1000.0 * np.asarray(dist_fn(pts.double().numpy()), dtype=np.float64).reshape(-1)
            sc = vertex_scores(torch.as_tensor(sd), band=1.0, deeper=c.deeper_mm, cap=c.cap_mm, w_deep=c.w_deep,
                               w_deeper=c.w_deeper, reward_out=c.reward_out_mm).numpy()
            if receptacle_field is not None:
                with torch.no_grad():
                    sc = sc - (1.0 + c.w_deep) * (receptacle_field(pts.float()) < 0.0).numpy()
            out[mask] = sc
        return out

    h = model.shaped.shape[1]
    link = model.weights.argmax(1).numpy()
    first = (LEFT_HAND_JOINTS if side == "left" else RIGHT_HAND_JOINTS)[0]
    finger_of = np.where((link >= first) & (link < first + 15), (link - first) // 3, -1)
    level_of = np.where(finger_of >= 0, (link - first) % 3, -1)
    inner = np.zeros(h, dtype=bool)
    inner[np.asarray(sets.contact, dtype=np.int64)] = True
    palm = finger_of < 0
    front, back = torch.as_tensor(np.flatnonzero(palm & inner)), torch.as_tensor(np.flatnonzero(palm & ~inner))
    scales = np.asarray(c.scales, dtype=np.float64)
    scales_t = torch.as_tensor(scales, dtype=params["transl"].dtype)
    # equal scores: the candidate nearest to no change (else argmax takes the first, the most open scale or the
    # most negative shift, even for a finger with nothing near); the palm's moves are the shifts, then the normal's
    steps = np.abs(np.log(scales))
    tie = 1e-3 * steps / max(float(steps.max()), 1e-12)
    shift_mm = np.abs(np.asarray(c.shifts_mm, dtype=np.float64))
    move_tie = np.concatenate([1e-3 * shift_mm / max(float(shift_mm.max(initial=0.0)), 1e-12),
                               1e-3 * np.abs(np.asarray(c.normal_mm, dtype=np.float64)) / 10.0])
    if not c.prefer_still:
        tie, move_tie = np.zeros_like(tie), np.zeros_like(move_tie)
    shifts = torch.as_tensor(c.shifts_mm, dtype=params["transl"].dtype) * 1e-3
    normal_steps = torch.as_tensor(c.normal_mm, dtype=params["transl"].dtype) * 1e-3
    rows = torch.arange(n)
    p = dict(params)
    with torch.no_grad():
        for _ in range(c.rounds):
            v0, _ = forward(p)
            sd0 = 1000.0 * np.asarray(dist_fn(v0.reshape(-1, 3).double().numpy())).reshape(n, h)
            near = np.abs(sd0) < c.reach_mm
            if len(shifts) and len(front) and len(back):
                if sets.palm_pair is not None:
                    d = v0[:, sets.palm_pair[1]] - v0[:, sets.palm_pair[0]]
                else:
                    d = v0[:, front].mean(1) - v0[:, back].mean(1)
                d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
                moves = d[:, None] * shifts[None, :, None]  # [n, m, 3]
                if len(normal_steps):  # and out along the object's mean normal at the deepest vertices
                    nd = _out_direction(normal_field, v0, sd0, c.cap_mm)
                    moves = torch.cat([moves, nd[:, None] * normal_steps[None, :, None]], 1)
                m = moves.shape[1]
                moves = moves.reshape(n * m, 3)
                arm = arm_translation(model, p, side).repeat_interleave(m, 0)
                cand = translate_hand({key: v.repeat_interleave(m, 0) for key, v in p.items()}, side, arm, moves)
                v, _ = forward(cand)
                s = score(v, np.repeat(near, m, 0)).reshape(n, m, h).sum(-1) - move_tie
                best = torch.as_tensor(s.argmax(1))
                p = translate_hand(p, side, arm.reshape(n, m, 3, 3, 3)[rows, best], moves.reshape(n, m, 3)[rows, best])
            hp = p[hand_key].reshape(n, 15, 3).clone()
            for lvl in range(3):
                cols = [3 * f + lvl for f in range(5)]
                fac = scales_t[None, :, None].expand(n, -1, 5)
                k = fac.shape[1]
                cand_hp = hp[:, None].repeat(1, k, 1, 1)
                cand_hp[:, :, cols] = cand_hp[:, :, cols] * fac[..., None]
                cand = {key: v.repeat_interleave(k, 0) for key, v in p.items()}
                cand[hand_key] = cand_hp.reshape(n * k, 45)
                v, _ = forward(cand)
                moved = level_of >= lvl  # the vertices this level's joints move (palm: −1)
                s = score(v, np.repeat(near & moved[None], k, 0)).reshape(n, k, h)
                for f in range(5):
                    total = s[:, :, (finger_of == f) & moved].sum(-1) - tie  # [n, k]
                    best = torch.as_tensor(total.argmax(1))
                    hp[:, 3 * f + lvl] = hp[:, 3 * f + lvl] * fac[rows, best, f][:, None]
            p = {**p, hand_key: hp.reshape(n, 45)}
    return p


def _out_direction(object_field, v: torch.Tensor, sd_mm: np.ndarray, cap_mm: float) -> torch.Tensor:
    """Unit directions [n, 3]: the mean outward normal (field gradient) over each sample's vertices at 1 mm or
    deeper, weighted by depth (capped at ``cap_mm``); where none is that deep, over those within 1 mm (zero where
    neither: no move)."""
    sd = torch.as_tensor(sd_mm, dtype=v.dtype)
    w = (-sd).clamp(min=0.0, max=cap_mm) * (sd <= -1.0)
    w = torch.where(w.sum(1, keepdim=True) > 0, w, (sd.abs() <= 1.0).to(v.dtype))
    sel = torch.nonzero(w > 0, as_tuple=True)  # only these vertices' gradients are needed
    out = torch.zeros(v.shape[0], 3, dtype=v.dtype)
    if len(sel[0]):
        x = v.detach()[sel].float().requires_grad_(True)
        with torch.enable_grad():
            (g,) = torch.autograd.grad(object_field(x).sum(), x)
        out.index_add_(0, sel[0], w[sel][:, None] * g.to(v.dtype))
    return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-12)
