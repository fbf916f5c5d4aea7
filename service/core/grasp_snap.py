"""Snap: a discrete search that settles a grasp's fingers and palm on the object's surface, scored like the metrics.

A gradient polish moves the hand by forces: every attracted vertex pulls, every penetrating vertex pushes, and it
comes to rest where the two balance, which leaves a share of vertices pressed in. The snap instead tries a few
candidate moves and keeps, for each part of the hand, the one that scores best on what the metrics count (DESIGN §7):
vertices in the contact band (−1 mm, +1 mm] score +1, vertices ≥ 1 mm inside score −``w_deep``, and those ≥ 2.5
mm inside a further −``w_deeper``. A *coarse* round widens the rewarded band outwards (``reward_out_m``: a vertex up
to, say, 10 mm out scores +1), so that fingers and a palm still some millimetres off the surface are brought in; the
polish (:mod:`service.core.grasping`) runs coarse rounds first and metric-band rounds after them. The weights were
chosen on 120 held-out grasps (mug, wine glass, pan) against the metric targets (contact ≥ 0.12 with penetration
≤ 2.9 % and the deepest vertex ≤ 2.8 mm).

Each round:

1. **Palm**: the whole hand shifted along its palm direction (``shifts_mm``) or out along the object's normal at its
   deepest vertex (``normal_mm``); the best shift for the whole hand is kept.
2. **Fingers**, one depth level of the kinematic tree at a time (proximal, middle, distal joints): every finger's
   joint at that level scaled by each of ``scales`` (its axis-angle times s: < 1 opens the finger, > 1 curls it),
   all candidates posed in one batched forward; each joint keeps the scale that scores best on the vertices it
   moves. The fingers' subtrees are disjoint, so the choices are independent.

Only vertices within ``reach_m`` of the surface at the round's start are scored (no candidate brings a vertex from
farther into the band), and a finger level's candidates pose only those of them that the level's joints move
(:meth:`SkinnedHand.vertex_rows`): a round costs one full forward, three subset forwards and a few nearest-sample
lookups.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from service.core.bodies.kinematics import depth_levels
from service.core.bodies.lean_mano import SkinnedHand

CAP_SCORE = -1000.0  # added to the score of a vertex past ``cap_m``: finds them again among the scores
CAP_PENALTY = 1e6
SignedDistance = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # v [..., 3] → (sd [...], normal)


@dataclass(frozen=True)
class SnapConfig:
    """Candidates and scoring of :func:`snap_grasps` (distances in metres unless named otherwise)."""

    rounds: int = 4
    scales: Sequence[float] = (0.8, 0.86, 0.91, 0.96, 1.0, 1.04, 1.09, 1.15, 1.25)
    shifts_mm: Sequence[float] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    normal_mm: Sequence[float] = (0.5, 1.0, 1.5, 2.0)
    band_m: float = 0.001  # the metrics' contact and penetration threshold
    reward_out_m: float | None = None  # the rewarded band's outer edge (None: band_m)
    w_deep: float = 1.8
    deeper_m: float = 0.0025
    w_deeper: float = 12.0
    cap_m: float = 0.003  # a candidate that leaves a vertex deeper than this loses to every one that does not
    reach_m: float = 0.025  # a round scores only the vertices this close to the surface at its start


def joint_levels(parents: Sequence[int]) -> tuple[list[list[int]], list[np.ndarray]]:
    """Joints by depth below the root ([level][finger]) and, per joint, the joints of its subtree (itself included)."""
    levels = depth_levels(list(parents))[1:]
    subtree = []
    for j in range(len(parents)):
        members = []
        for k in range(len(parents)):
            q = k
            while q > 0 and q != j:
                q = parents[q]
            if q == j:
                members.append(k)
        subtree.append(np.asarray(members))
    return levels, subtree


def vertex_scores(sd: torch.Tensor, *, band: float, deeper: float, cap: float, w_deep: float, w_deeper: float,
                  reward_out: float | None = None) -> torch.Tensor:
    """Each vertex's snap score from its signed distance (any unit, the thresholds' own): +1 in (−band,
    reward_out] (default: band), −w_deep at −band or deeper, a further −w_deeper at −deeper, and ``CAP_SCORE``
    more past −cap, which finds such vertices again among the scores."""
    edges = (-cap, -deeper, -band, band if reward_out is None else reward_out)
    deep = -w_deep - w_deeper
    table = torch.tensor([CAP_SCORE + deep, deep, -w_deep, 1.0, 0.0], dtype=sd.dtype)
    bucket = (sd > edges[0]).to(torch.uint8)  # edges[i − 1] < sd ≤ edges[i] → bucket i (faster than bucketize)
    for e in edges[1:]:
        bucket += sd > e
    return table.index_select(0, bucket.view(-1).long()).view(sd.shape)


_LEVELS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


@dataclass(frozen=True)
class FingerLevel:
    """One depth level of the fingers, as the snap scales it: its joints (one per finger), their columns in the
    15-joint finger pose, which of the joints' subtrees each vertex's dominant joint is in ([V, n] one-hot: the
    fingers are disjoint) and whether a vertex moves with the level at all ([V])."""

    joints: list[int]
    cols: torch.Tensor
    member: torch.Tensor
    moved: torch.Tensor


def finger_levels(hand: SkinnedHand) -> list[FingerLevel]:
    """The finger levels of ``hand`` (proximal joints first), built once per hand."""
    if hand not in _LEVELS:
        levels, subtree = joint_levels(hand.parents)
        out = []
        for lvl in levels:
            member = torch.as_tensor(np.stack([np.isin(hand.vertex_link, subtree[j]) for j in lvl], 1))
            out.append(FingerLevel(list(lvl), torch.tensor([j - 1 for j in lvl]), member, member.any(1)))
            if len(out) > 1 and bool((out[-1].moved & ~out[-2].moved).any()):
                raise ValueError("a finger level moves vertices that the level above it does not")
        _LEVELS[hand] = out
    return _LEVELS[hand]


def snap_grasps(hand: SkinnedHand, palm_pair: tuple[int, int],
                signed_distance: SignedDistance, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor,
                config: SnapConfig = SnapConfig(),
                forbidden: Callable[[torch.Tensor], torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Settle B grasps (MANO go [B,3], hp [B,45], tr [B,3]) on the object (see the module docstring) → (go, hp, tr).

    ``hand`` is the lean MANO forward; ``signed_distance`` gives the object's signed distance and outward normal
    of points; ``forbidden`` (optional) marks vertices that must not be where they are (inside the receptacle) —
    they score as penetrating."""
    c = config
    dtype = go.dtype
    levels = finger_levels(hand)
    scales = torch.as_tensor(list(c.scales), dtype=dtype)
    k = len(scales)
    b = go.shape[0]
    rows = torch.arange(b)
    a_i, b_i = palm_pair
    shifts = torch.as_tensor(list(c.shifts_mm), dtype=dtype)[None, :, None] * 1e-3
    normal = torch.as_tensor(list(c.normal_mm), dtype=dtype)[None, :, None] * 1e-3
    # how many levels move each vertex: the vertices a level moves are those with at least its depth
    depth = torch.stack([lvl.moved for lvl in levels]).sum(0).to(torch.int8)
    thresholds = torch.arange(1, len(levels) + 2, dtype=torch.int8)  # near; near and moved by level 1, 2, ...
    # per level, the finger pose of each candidate is the current one times these (the level's joints scaled)
    factors = []
    for lvl in levels:
        f = torch.ones(k, 15, 1, dtype=dtype)
        f[:, lvl.cols] = scales[:, None, None]
        factors.append(f)

    def score(v: torch.Tensor) -> torch.Tensor:
        sd, _ = signed_distance(v)
        s = vertex_scores(sd, band=c.band_m, deeper=c.deeper_m, cap=c.cap_m, w_deep=c.w_deep, w_deeper=c.w_deeper,
                          reward_out=c.reward_out_m)
        if forbidden is not None:
            s = s - (1.0 + c.w_deep) * forbidden(v).to(s.dtype)
        return s

    with torch.no_grad():
        go, hp, tr = go.clone(), hp.clone().reshape(b, 15, 3), tr.clone()
        go_k = go.repeat_interleave(k, 0)
        for _ in range(c.rounds):
            v0 = hand(go, hp.reshape(b, 45), tr)
            d = v0[:, b_i] - v0[:, a_i]
            d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            sd0, n0 = signed_distance(v0)
            n_deep = n0[rows, sd0.argmin(1)]
            # no candidate moves a vertex farther from the surface than reach_m into the band: score the rest only
            near = sd0.abs() < c.reach_m
            # one sort serves every stage: near vertices first, those that more levels move before the others, so
            # that each stage's vertices (near and moved by its level) are a prefix of every row
            key = near.to(torch.int8) * (depth + 1)
            order = torch.argsort(key, dim=1, descending=True, stable=True)
            key = key.gather(1, order)
            counts = (key[:, :, None] >= thresholds).sum(1).amax(0).clamp_min(1).tolist()
            # each stage's vertices (0: palm, ℓ: finger level ℓ), padded to the longest row [B, R], and validity
            stages = [(order[:, :r], (key[:, :r] >= t).to(dtype)) for r, t in zip(counts, thresholds, strict=True)]
            idx, valid = stages[0]
            moves = torch.cat([d[:, None] * shifts, n_deep[:, None] * normal], 1)  # [B, M, 3]
            sm = score(v0.gather(1, idx[..., None].expand(-1, -1, 3))[:, None] + moves[:, :, None]) * valid[:, None]
            total = sm.sum(-1) - CAP_PENALTY * (sm <= CAP_SCORE).any(-1).to(sm.dtype)
            tr = tr + moves[rows, total.argmax(1)]
            tr_k = tr.repeat_interleave(k, 0)
            for stage, (lvl, factor) in enumerate(zip(levels, factors, strict=True), 1):
                idx, valid = stages[stage]  # near vertices that this level's joints move
                cand = (hp[:, None] * factor).reshape(b * k, 45)  # [B·K, 45]
                v = hand.vertex_rows(go_k, cand, tr_k, idx)  # [B, R, K, 3]
                s = score(v) * valid[..., None]  # [B, R, K]
                m = lvl.member.index_select(0, idx.reshape(-1)).view(b, idx.shape[1], -1).transpose(1, 2).to(dtype)
                over = (m @ (s <= CAP_SCORE).to(dtype)) > 0  # [B, n, K]: a vertex of the joint past the cap
                best = (m @ s - CAP_PENALTY * over.to(dtype)).argmax(2)  # [B, n]
                hp[:, lvl.cols] = hp[:, lvl.cols] * scales[best][..., None]
    return go, hp.reshape(b, 45), tr
