"""Snap: a discrete search that settles a grasp's fingers and palm on the object's surface, scored like the metrics.

A gradient polish moves the hand by forces: every attracted vertex pulls, every penetrating vertex pushes, and it
comes to rest where the two balance, which leaves a share of vertices pressed in. The snap instead tries a few
candidate moves and keeps, for each part of the hand, the one that scores best on what the metrics count (DESIGN §7):
vertices in the contact band (−1 mm, +1 mm] score +1, vertices ≥ 1 mm inside score −``w_deep``, and those ≥ 2.5
mm inside a further −``w_deeper``. The weights were chosen on 120 held-out grasps (mug, wine glass, pan) against the
metric targets (contact ≥ 0.12 with penetration ≤ 2.9 % and the deepest vertex ≤ 2.8 mm).

Each round:

1. **Palm**: the whole hand shifted along its palm direction (``shifts_mm``) or out along the object's normal at its
   deepest vertex (``normal_mm``); the best shift for the whole hand is kept.
2. **Fingers**, one depth level of the kinematic tree at a time (proximal, middle, distal joints): every finger's
   joint at that level scaled by each of ``scales`` (its axis-angle times s: < 1 opens the finger, > 1 curls it),
   all candidates posed in one batched forward; each joint keeps the scale that scores best on the vertices it
   moves. The fingers' subtrees are disjoint, so the choices are independent.

The candidates of one step are posed together, so a round costs three batched forwards and a few nearest-sample
lookups — of the vertices within ``reach_m`` of the surface at the round's start only: no candidate brings a vertex
from farther into the contact band.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from service.core.bodies.lean_mano import depth_levels

CAP_SCORE = -1000.0  # added to the score of a vertex past ``cap_m``: finds them again among the scores
CAP_PENALTY = 1e6
Forward = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]  # (go, hp, tr) → vertices [B, V, 3]
SignedDistance = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # v [..., 3] → (sd [...], normal)


@dataclass(frozen=True)
class SnapConfig:
    """Candidates and scoring of :func:`snap_grasps` (distances in metres unless named otherwise)."""

    rounds: int = 4
    scales: Sequence[float] = (0.8, 0.86, 0.91, 0.96, 1.0, 1.04, 1.09, 1.15, 1.25)
    shifts_mm: Sequence[float] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    normal_mm: Sequence[float] = (0.5, 1.0, 1.5, 2.0)
    band_m: float = 0.001  # the metrics' contact and penetration threshold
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


def _score(sd: torch.Tensor, c: SnapConfig) -> torch.Tensor:
    band = ((sd > -c.band_m) & (sd <= c.band_m)).to(sd.dtype)
    return band - c.w_deep * (sd <= -c.band_m).to(sd.dtype) - c.w_deeper * (sd <= -c.deeper_m).to(sd.dtype)


def snap_grasps(forward: Forward, parents: Sequence[int], vertex_link: np.ndarray, palm_pair: tuple[int, int],
                signed_distance: SignedDistance, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor,
                config: SnapConfig = SnapConfig(),
                forbidden: Callable[[torch.Tensor], torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Settle B grasps (MANO go [B,3], hp [B,45], tr [B,3]) on the object (see the module docstring) → (go, hp, tr).

    ``vertex_link`` [V] is each vertex's dominant joint; ``signed_distance`` gives the object's signed distance and
    outward normal of points; ``forbidden`` (optional) marks vertices that must not be where they are (inside the
    receptacle) — they score as penetrating."""
    c = config
    levels, subtree = joint_levels(parents)
    masks = {j: torch.as_tensor(np.isin(vertex_link, subtree[j]), dtype=go.dtype) for lvl in levels for j in lvl}
    scales = torch.as_tensor(list(c.scales), dtype=go.dtype)
    k = len(scales)
    b = go.shape[0]
    rows = torch.arange(b)
    a_i, b_i = palm_pair

    def score(v: torch.Tensor) -> torch.Tensor:
        sd, _ = signed_distance(v)
        s = _score(sd, c) + CAP_SCORE * (sd <= -c.cap_m).to(sd.dtype)  # marks vertices past the cap
        if forbidden is not None:
            s = s - (1.0 + c.w_deep) * forbidden(v).to(s.dtype)
        return s

    with torch.no_grad():
        go, hp, tr = go.clone(), hp.clone().reshape(b, 15, 3), tr.clone()
        for _ in range(c.rounds):
            v0 = forward(go, hp.reshape(b, 45), tr)
            d = v0[:, b_i] - v0[:, a_i]
            d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            sd0, n0 = signed_distance(v0)
            n_deep = n0[rows, sd0.argmin(1)]
            # no candidate moves a vertex farther from the surface than reach_m into the band: score the rest only
            near = sd0.abs() < c.reach_m
            idx = torch.argsort((~near).to(torch.int8), dim=1, stable=True)[:, :max(int(near.sum(1).max()), 1)]
            valid = near.gather(1, idx).to(go.dtype)  # [B, R]
            pick = idx[..., None].expand(-1, -1, 3)
            moves = torch.stack([d * (s * 1e-3) for s in c.shifts_mm] + [n_deep * (s * 1e-3) for s in c.normal_mm], 1)
            sm = score(v0.gather(1, pick)[:, None] + moves[:, :, None]) * valid[:, None]  # [B, M, R]
            total = sm.sum(-1) - CAP_PENALTY * (sm <= CAP_SCORE).any(-1).to(sm.dtype)
            tr = tr + moves[rows, total.argmax(1)]
            pick_k = pick.repeat_interleave(k, 0)
            for lvl in levels:
                cols = [j - 1 for j in lvl]
                cand = hp[:, None].repeat(1, k, 1, 1)  # [B, K, 15, 3]
                cand[:, :, cols] = cand[:, :, cols] * scales[None, :, None, None]
                v = forward(go.repeat_interleave(k, 0), cand.reshape(b * k, 45), tr.repeat_interleave(k, 0))
                s = score(v.gather(1, pick_k)).reshape(b, k, -1) * valid[:, None]  # [B, K, R]
                for j in lvl:
                    m = masks[j][idx][:, None]  # [B, 1, R]
                    over = ((s <= CAP_SCORE) & (m > 0)).any(-1).to(s.dtype)
                    best = ((s * m).sum(-1) - CAP_PENALTY * over).argmax(1)  # [B]
                    hp[:, j - 1] = hp[:, j - 1] * scales[best][:, None]
    return go, hp.reshape(b, 45), tr
