"""Snap: a discrete search that settles a grasp's fingers and palm on the object's surface, scored like the metrics.

Each round tries candidate moves and keeps, for each part of the hand, the one that scores best on what the
metrics count (DESIGN §7): vertices in the contact band (−1 mm, +1 mm] score +1, vertices ≥ 1 mm inside
−``w_deep``, ≥ 2.5 mm inside a further −``w_deeper``; a *coarse* round widens the rewarded band outwards
(``reward_out_m``) to bring in fingers still some millimetres off. First the **palm**: the whole hand shifted along
its palm direction or out along the normal at its deepest vertex; then the **fingers**, one depth level of the
kinematic tree at a time, each joint's axis-angle scaled by each of ``scales`` (the fingers' subtrees are disjoint,
so the choices are independent). Only vertices within ``reach_m`` of the surface are scored.

Compiled with numba, posing with MANO's own skinning (:mod:`service.core.bodies.skinning_kernels`): at the service's
batch sizes torch operations cost more in dispatch than in arithmetic. Why a snap after the gradient steps, and the
schedule: ``docs/decisions/grasp-polish.md``; the kernels' figures: ``docs/decisions/compiled-grasp-kernels.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import torch

from service.core.bodies.hand_kernels import compiled_hand
from service.core.bodies.kinematics import depth_levels, subtrees
from service.core.bodies.lean_mano import SkinnedHand
from service.core.bodies.skinning_kernels import pose_joints, posed_vertices, skin_vertex
from service.core.cache import once_per
from service.core.geometry.distance_field import ForbiddenGrid, trilinear
from service.core.geometry.plane_grid import PlaneGrid, plane_signed
from service.core.parallel import run_chunks

CAP_SCORE = -1000.0  # added to the score of a vertex past ``cap_m``: finds them again among the scores
CAP_PENALTY = 1e6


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
    return depth_levels(list(parents))[1:], subtrees(parents)


def score_bins(*, band: float, deeper: float, cap: float, w_deep: float, w_deeper: float,
               reward_out: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The snap's scoring rule as bins: a signed distance past i of the four ``edges`` scores ``table[i]`` (see
    :func:`vertex_scores`)."""
    deep = -w_deep - w_deeper
    return (np.array([-cap, -deeper, -band, band if reward_out is None else reward_out]),
            np.array([CAP_SCORE + deep, deep, -w_deep, 1.0, 0.0]))


def vertex_scores(sd: torch.Tensor, *, band: float, deeper: float, cap: float, w_deep: float, w_deeper: float,
                  reward_out: float | None = None) -> torch.Tensor:
    """Each vertex's snap score from its signed distance (any unit, the thresholds' own): +1 in (−band,
    reward_out] (default: band), −w_deep at −band or deeper, a further −w_deeper at −deeper, and ``CAP_SCORE``
    more past −cap, which finds such vertices again among the scores."""
    edges, values = score_bins(band=band, deeper=deeper, cap=cap, w_deep=w_deep, w_deeper=w_deeper,
                               reward_out=reward_out)
    table = torch.as_tensor(values, dtype=sd.dtype)
    bucket = (sd > edges[0]).to(torch.uint8)  # edges[i − 1] < sd ≤ edges[i] → bucket i (faster than bucketize)
    for e in edges[1:]:
        bucket += sd > e
    return table.index_select(0, bucket.view(-1).long()).view(sd.shape)


@dataclass(frozen=True)
class SnapLevels:
    """The finger levels as the compiled search scales them: per level, its five joints' columns in the finger
    pose [15] ([L, F]) and each vertex's finger (−1: the level does not move it) ([L, V]), and per vertex how many
    levels move it ([V]; the levels are nested)."""

    level_cols: np.ndarray
    finger_of: np.ndarray
    depth: np.ndarray


def snap_levels(hand: SkinnedHand) -> SnapLevels:
    """The :class:`SnapLevels` of ``hand``, built once per hand."""

    def build() -> SnapLevels:
        levels, subtree = joint_levels(hand.parents)
        finger_of = np.full((len(levels), len(hand.vertex_link)), -1, dtype=np.int64)
        for li, lvl in enumerate(levels):
            for f, j in enumerate(lvl):
                finger_of[li, np.isin(hand.vertex_link, subtree[j])] = f
            if li and bool(((finger_of[li] >= 0) & (finger_of[li - 1] < 0)).any()):
                raise ValueError("a finger level moves vertices that the level above it does not")
        return SnapLevels(np.asarray([[j - 1 for j in lvl] for lvl in levels], dtype=np.int64), finger_of,
                          (finger_of >= 0).sum(0).astype(np.int64))

    return once_per(hand, "snap-levels", build)


def snap_grasps(hand: SkinnedHand, palm_pair: tuple[int, int], surface: PlaneGrid, go: torch.Tensor,
                hp: torch.Tensor, tr: torch.Tensor, config: SnapConfig = SnapConfig(),
                forbidden: ForbiddenGrid | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Settle B grasps (right-hand MANO go [B,3], hp [B,45], tr [B,3]) on the object (see the module docstring)
    → (go, hp, tr).

    ``hand`` is the lean MANO forward; ``surface`` the object's signed distance and outward normals in the hand's
    frame; ``forbidden`` (optional) a signed-distance grid that vertices must stay out of (the receptacle): those
    inside score as penetrating."""
    c = config
    lv = snap_levels(hand)
    hp_out = hp.detach().double().numpy().reshape(-1, 15, 3).copy()
    tr_out = tr.detach().double().numpy().copy()
    f = forbidden or ForbiddenGrid.none()
    edges, table = score_bins(band=c.band_m, deeper=c.deeper_m, cap=c.cap_m, w_deep=c.w_deep, w_deeper=c.w_deeper,
                              reward_out=c.reward_out_m)
    go_in = np.ascontiguousarray(go.detach().double().numpy())
    rest = (*compiled_hand(hand).arrays(), lv.level_cols, lv.finger_of, lv.depth, int(palm_pair[0]),
            int(palm_pair[1]), *surface.arrays(), np.asarray(c.scales, dtype=np.float64),
            np.asarray(c.shifts_mm, dtype=np.float64) * 1e-3, np.asarray(c.normal_mm, dtype=np.float64) * 1e-3,
            edges, table, 1.0 + c.w_deep, c.reach_m, int(c.rounds), *f.arrays())
    # each grasp settles on its own: chunks of them on every core (service/core/parallel.py)
    run_chunks(lambda lo, hi: _snap(go_in[lo:hi], hp_out[lo:hi], tr_out[lo:hi], *rest), len(go_in))
    return (go.clone(), torch.from_numpy(hp_out.reshape(-1, 45)).to(hp.dtype),
            torch.from_numpy(tr_out).to(tr.dtype))


@numba.njit(cache=True, inline="always")
def _score(x, y, z, grid, planes, shift, hi, strides, inv_res, table, edges) -> float:
    """One vertex's score, as :func:`vertex_scores` gives it."""
    sd, _ = plane_signed(x, y, z, grid, planes, shift, hi, strides, inv_res)
    # (branch-free: on the surface the comparisons are coin flips, and mispredicted branches cost more than this)
    return table[int(sd > edges[0]) + int(sd > edges[1]) + int(sd > edges[2]) + int(sd > edges[3])]


@numba.njit(cache=True)
def _inside(x, y, z, volume, lo, inv_res, mirror_x, origin) -> bool:
    """Whether a point of the hand's frame is inside the forbidden grid (a call of its own, kept out of the hot
    loops when nothing is forbidden)."""
    return trilinear((-x if mirror_x else x) + origin[0], y + origin[1], z + origin[2], volume, lo, inv_res) < 0.0


@numba.njit(cache=True, inline="always")
def _best(totals, capped) -> int:
    """The candidate with the highest total, those with a vertex past the cap penalised by ``CAP_PENALTY``."""
    best, best_total = 0, -np.inf
    for m in range(len(totals)):
        total = totals[m] - (CAP_PENALTY if capped[m] else 0.0)
        if total > best_total:
            best, best_total = m, total
    return best


@numba.njit(cache=True, nogil=True)
def _snap(go, hp, tr, rest_vertices, rest_joints, parents, weight_joints, weights, pose_dirs, level_cols, finger_of,
          depth, palm_a, palm_b, grid, planes, shift, hi, strides, inv_res, scales, shifts, normal_steps, edges,
          table, forbid_w, reach, rounds, volume, vol_lo, vol_inv_res, mirror_x, origin) -> None:
    """The snap's rounds (see the module docstring) on every grasp, vertices scored by the bins of
    :func:`score_bins` (less ``forbid_w`` inside the forbidden grid); updates hp [B,15,3] and tr [B,3] in place."""
    n_j, n_v = len(parents), len(rest_vertices)
    n_lvl, n_f = level_cols.shape
    n_k, n_m = len(scales), len(shifts) + len(normal_steps)
    forbid = volume.shape[0] > 0
    # the joints of every candidate pose; a vertex is posed and scored under all candidates in turn, so that the
    # grid cells it looks up stay in cache
    rot, glob, pos = np.empty((n_k, n_j, 3, 3)), np.empty((n_k, n_j, 3, 3)), np.empty((n_k, n_j, 3))
    v0, moves = np.empty((n_v, 3)), np.empty((n_m, 3))
    near = np.empty(n_v, np.int64)
    sums, over = np.empty((n_f, n_k)), np.empty((n_f, n_k), np.bool_)
    totals, capped = np.empty(n_m), np.empty(n_m, np.bool_)
    hp_k = np.empty((15, 3))
    for b in range(go.shape[0]):
        for _ in range(rounds):
            posed_vertices(go[b], hp[b], tr[b], rest_vertices, rest_joints, parents, weight_joints, weights, pose_dirs,
                           rot[0], glob[0], pos[0], v0)
            plane, deepest_sd, n_near = 0, np.inf, 0  # (plane: the deepest vertex's)
            for i in range(n_v):
                sd, pf = plane_signed(v0[i, 0], v0[i, 1], v0[i, 2], grid, planes, shift, hi, strides, inv_res)
                if sd < deepest_sd:
                    plane, deepest_sd = pf, sd
                if abs(sd) < reach:  # no candidate brings a vertex from farther into the band
                    near[n_near] = i
                    n_near += 1
            d = v0[palm_b] - v0[palm_a]
            d /= max(np.sqrt((d * d).sum()), 1e-12)
            for m in range(len(shifts)):
                moves[m] = d * shifts[m]
            for m in range(len(normal_steps)):
                moves[len(shifts) + m] = planes[plane, :3] * normal_steps[m]
            # the palm: the best move of the whole hand (the score-and-forbid lines here and in the finger loop are
            # written out, not an inlined helper: docs/decisions/compiled-grasp-kernels.md)
            totals[:], capped[:] = 0.0, False
            for q in range(n_near):
                i = near[q]
                for m in range(n_m):
                    x, y, z = v0[i, 0] + moves[m, 0], v0[i, 1] + moves[m, 1], v0[i, 2] + moves[m, 2]
                    s = _score(x, y, z, grid, planes, shift, hi, strides, inv_res, table, edges)
                    if forbid and _inside(x, y, z, volume, vol_lo, vol_inv_res, mirror_x, origin):
                        s -= forbid_w
                    totals[m] += s
                    capped[m] |= s <= CAP_SCORE
            tr[b] += moves[_best(totals, capped)]
            # the fingers, one level at a time: every finger's joint at the level scaled by each candidate
            for lvl in range(n_lvl):
                for k in range(n_k):
                    hp_k[:] = hp[b]
                    for f in range(n_f):
                        hp_k[level_cols[lvl, f]] *= scales[k]
                    pose_joints(go[b], hp_k, tr[b], rest_joints, parents, rot[k], glob[k], pos[k])
                sums[:], over[:] = 0.0, False
                for q in range(n_near):
                    i = near[q]
                    f = finger_of[lvl, i]
                    if depth[i] <= lvl or f < 0:
                        continue
                    for k in range(n_k):
                        x, y, z = skin_vertex(i, rest_vertices, rest_joints, weight_joints, weights, pose_dirs, rot[k],
                                              glob[k], pos[k])
                        s = _score(x, y, z, grid, planes, shift, hi, strides, inv_res, table, edges)
                        if forbid and _inside(x, y, z, volume, vol_lo, vol_inv_res, mirror_x, origin):
                            s -= forbid_w
                        sums[f, k] += s
                        over[f, k] |= s <= CAP_SCORE
                for f in range(n_f):
                    hp[b, level_cols[lvl, f]] *= scales[_best(sums[f], over[f])]
