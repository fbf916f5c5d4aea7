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
farther into the band); a finger level's candidates score only those of them that the level's joints move.

The search is compiled (numba): a round poses and scores some 25–30k candidate vertices, each a few dozen flops and
two table lookups (:func:`~service.core.plane_grid.plane_signed`), which as batched torch operations cost more in
dispatch than in arithmetic at the batch sizes the service sees. Posing is MANO's own linear-blend skinning, with pose
blend shapes where the asset has them (:class:`SnapHand`).
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import torch

from service.core.bodies.kinematics import depth_levels
from service.core.bodies.lean_mano import SkinnedHand
from service.core.plane_grid import PlaneGrid, plane_signed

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


@dataclass(frozen=True)
class SnapHand:
    """The hand as the compiled search poses it (MANO joint order, float64): rest vertices and joints, skinning
    weights as per-vertex lists of (joint, weight), pose blend shapes per vertex ([V, 3, 9(J−1)]; empty without
    them), and per finger level its five joints' pose columns and each vertex's finger (−1: not moved)."""

    rest_vertices: np.ndarray
    rest_joints: np.ndarray
    parents: np.ndarray
    weight_joints: np.ndarray  # int64 [V, W] (padded with joint 0 at weight 0)
    weights: np.ndarray  # [V, W]
    pose_dirs: np.ndarray  # [V, 3, 9(J−1)] or [0, 3, 0]
    level_cols: np.ndarray  # int64 [L, F]: columns of the finger pose [15] scaled per level and finger
    finger_of: np.ndarray  # int64 [L, V]
    depth: np.ndarray  # int64 [V]: how many levels move each vertex (they are nested)


_HANDS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def snap_hand(hand: SkinnedHand) -> SnapHand:
    """The :class:`SnapHand` of ``hand``, built once per hand."""
    if hand not in _HANDS:
        levels, subtree = joint_levels(hand.parents)
        if any(p >= k for k, p in enumerate(hand.parents) if k):
            raise ValueError("the snap needs every joint's parent before it in the joint order")
        finger_of = np.full((len(levels), len(hand.vertex_link)), -1, dtype=np.int64)
        for li, lvl in enumerate(levels):
            for f, j in enumerate(lvl):
                finger_of[li, np.isin(hand.vertex_link, subtree[j])] = f
            if li and bool(((finger_of[li] >= 0) & (finger_of[li - 1] < 0)).any()):
                raise ValueError("a finger level moves vertices that the level above it does not")
        w = hand.lbs_weights
        width = int((w > 0).sum(1).max())
        wj = np.argsort(-w, axis=1, kind="stable")[:, :width]
        pd = hand.pose_dirs
        pd = (np.zeros((0, 3, 0)) if pd is None
              else np.ascontiguousarray(pd.reshape(pd.shape[0], -1, 3).transpose(1, 2, 0)))
        _HANDS[hand] = SnapHand(
            rest_vertices=hand.rest_vertices, rest_joints=hand.rest_joints,
            parents=np.asarray(hand.parents, dtype=np.int64), weight_joints=np.ascontiguousarray(wj),
            weights=np.ascontiguousarray(np.take_along_axis(w, wj, 1)), pose_dirs=pd,
            level_cols=np.asarray([[j - 1 for j in lvl] for lvl in levels], dtype=np.int64), finger_of=finger_of,
            depth=(finger_of >= 0).sum(0).astype(np.int64))
    return _HANDS[hand]


def snap_grasps(hand: SkinnedHand, palm_pair: tuple[int, int], surface: PlaneGrid, go: torch.Tensor,
                hp: torch.Tensor, tr: torch.Tensor, config: SnapConfig = SnapConfig(),
                forbidden: ForbiddenGrid | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Settle B grasps (right-hand MANO go [B,3], hp [B,45], tr [B,3]) on the object (see the module docstring)
    → (go, hp, tr).

    ``hand`` is the lean MANO forward; ``surface`` the object's signed distance and outward normals in the hand's
    frame; ``forbidden`` (optional) a signed-distance grid that vertices must stay out of (the receptacle): those
    inside score as penetrating."""
    c = config
    h = snap_hand(hand)
    hp_out = hp.detach().double().numpy().reshape(-1, 15, 3).copy()
    tr_out = tr.detach().double().numpy().copy()
    f = forbidden or ForbiddenGrid.none()
    _snap(go.detach().double().numpy(), hp_out, tr_out, h.rest_vertices, h.rest_joints, h.parents,
          h.weight_joints, h.weights, h.pose_dirs, h.level_cols, h.finger_of, h.depth, int(palm_pair[0]),
          int(palm_pair[1]), *surface.arrays(), np.asarray(c.scales, dtype=np.float64),
          np.asarray(c.shifts_mm, dtype=np.float64) * 1e-3, np.asarray(c.normal_mm, dtype=np.float64) * 1e-3,
          c.band_m, c.band_m if c.reward_out_m is None else c.reward_out_m, c.deeper_m, c.cap_m, c.w_deep,
          c.w_deeper, c.reach_m, int(c.rounds), f.volume, f.lo, f.inv_res, f.mirror_x, f.origin)
    return (go.clone(), torch.from_numpy(hp_out.reshape(-1, 45)).to(hp.dtype),
            torch.from_numpy(tr_out).to(tr.dtype))


@dataclass(frozen=True)
class ForbiddenGrid:
    """A signed-distance grid (trilinear, clamped at its border) that the snap keeps vertices out of, with the map
    from the hand's frame to the grid's: world = (x mirrored if ``mirror_x``) + ``origin``."""

    volume: np.ndarray  # float32 [Z, Y, X], z first as torch's grid_sample takes it (empty: nothing forbidden)
    lo: np.ndarray  # [3] world position of node (0, 0, 0)
    inv_res: float
    mirror_x: bool
    origin: np.ndarray

    @classmethod
    def none(cls) -> ForbiddenGrid:
        return cls(np.zeros((0, 0, 0), np.float32), np.zeros(3), 1.0, False, np.zeros(3))


@numba.njit(cache=True)
def _trilinear(x: float, y: float, z: float, volume, lo, inv_res) -> float:
    """The grid's value at (x, y, z): trilinear between nodes, coordinates clamped to the grid (as ``grid_sample``
    with border padding and aligned corners)."""
    nz, ny, nx = volume.shape
    qx = min(max((x - lo[0]) * inv_res, 0.0), nx - 1.0)
    qy = min(max((y - lo[1]) * inv_res, 0.0), ny - 1.0)
    qz = min(max((z - lo[2]) * inv_res, 0.0), nz - 1.0)
    i, j, k = min(int(qx), nx - 2), min(int(qy), ny - 2), min(int(qz), nz - 2)
    ux, uy, uz = qx - i, qy - j, qz - k
    out = 0.0
    for di in range(2):
        wx = ux if di else 1.0 - ux
        for dj in range(2):
            wy = uy if dj else 1.0 - uy
            for dk in range(2):
                out += wx * wy * (uz if dk else 1.0 - uz) * volume[k + dk, j + dj, i + di]
    return out


@numba.njit(cache=True)
def _rodrigues(ax: float, ay: float, az: float, r: np.ndarray) -> None:
    """R = cos θ·I + (sin θ/θ)·[ω]× + (2 sin²(θ/2)/θ²)·ωωᵀ into r [3, 3] (θ clamped at 1e-12)."""
    theta = np.sqrt(max(ax * ax + ay * ay + az * az, 1e-24))
    half = np.sin(0.5 * theta) / theta
    cos, a, bb = np.cos(theta), np.sin(theta) / theta, 2.0 * half * half
    w = (ax, ay, az)
    for i in range(3):
        for j in range(3):
            r[i, j] = bb * w[i] * w[j] + (cos if i == j else 0.0)
    r[0, 1] -= a * az
    r[0, 2] += a * ay
    r[1, 0] += a * az
    r[1, 2] -= a * ax
    r[2, 0] -= a * ay
    r[2, 1] += a * ax


@numba.njit(cache=True)
def _pose(go, hp, tr, rest_joints, parents, rot, glob, pos) -> None:
    """Local rotations rot [J,3,3], global rotations glob [J,3,3] and joint positions pos [J,3] of one pose."""
    _rodrigues(go[0], go[1], go[2], rot[0])
    for k in range(1, len(parents)):
        _rodrigues(hp[k - 1, 0], hp[k - 1, 1], hp[k - 1, 2], rot[k])
    glob[0] = rot[0]
    for r in range(3):
        pos[0, r] = rest_joints[0, r] + tr[r]
    for k in range(1, len(parents)):
        p = parents[k]
        for r in range(3):
            acc = pos[p, r]
            for c in range(3):
                glob[k, r, c] = (glob[p, r, 0] * rot[k, 0, c] + glob[p, r, 1] * rot[k, 1, c]
                                 + glob[p, r, 2] * rot[k, 2, c])
                acc += glob[p, r, c] * (rest_joints[k, c] - rest_joints[p, c])
            pos[k, r] = acc


@numba.njit(cache=True, inline="always")
def _vertex(i, rest_vertices, rest_joints, weight_joints, weights, pose_dirs, rot, glob, pos
            ) -> tuple[float, float, float]:
    """Vertex i of the posed hand: LBS, with pose blend shapes where the hand has them."""
    vx, vy, vz = rest_vertices[i, 0], rest_vertices[i, 1], rest_vertices[i, 2]
    if pose_dirs.shape[0]:
        for k in range(1, rot.shape[0]):
            for r in range(3):
                for s in range(3):
                    feat = rot[k, r, s] - (1.0 if r == s else 0.0)
                    row = (k - 1) * 9 + r * 3 + s
                    vx += feat * pose_dirs[i, 0, row]
                    vy += feat * pose_dirs[i, 1, row]
                    vz += feat * pose_dirs[i, 2, row]
    ox, oy, oz = 0.0, 0.0, 0.0
    for m in range(weight_joints.shape[1]):
        w = weights[i, m]
        if w == 0.0:
            continue
        k = weight_joints[i, m]
        dx, dy, dz = vx - rest_joints[k, 0], vy - rest_joints[k, 1], vz - rest_joints[k, 2]
        ox += w * (pos[k, 0] + glob[k, 0, 0] * dx + glob[k, 0, 1] * dy + glob[k, 0, 2] * dz)
        oy += w * (pos[k, 1] + glob[k, 1, 0] * dx + glob[k, 1, 1] * dy + glob[k, 1, 2] * dz)
        oz += w * (pos[k, 2] + glob[k, 2, 0] * dx + glob[k, 2, 1] * dy + glob[k, 2, 2] * dz)
    return ox, oy, oz


@numba.njit(cache=True)
def posed_vertices(go, hp, tr, rest_vertices, rest_joints, parents, weight_joints, weights, pose_dirs, rot, glob, pos,
                   out) -> None:
    """All vertices of one pose (go [3], hp [15, 3], tr [3]) into out [V, 3]; rot, glob, pos take its joints."""
    _pose(go, hp, tr, rest_joints, parents, rot, glob, pos)
    for i in range(len(rest_vertices)):
        out[i, 0], out[i, 1], out[i, 2] = _vertex(i, rest_vertices, rest_joints, weight_joints, weights, pose_dirs,
                                                  rot, glob, pos)


@numba.njit(cache=True, inline="always")
def _vertex_candidates(i, rest_vertices, rest_joints, weight_joints, weights, glob_k, pos_k, ox, oy, oz) -> None:
    """Vertex i under every candidate pose (joints' global rotations [J,3,3,K] and positions [J,3,K], candidates
    last so that the loop over them vectorises) into ox, oy, oz [K]: :func:`_vertex` without pose blend shapes."""
    vx, vy, vz = rest_vertices[i, 0], rest_vertices[i, 1], rest_vertices[i, 2]
    ox[:], oy[:], oz[:] = 0.0, 0.0, 0.0
    for m in range(weight_joints.shape[1]):
        w = weights[i, m]
        if w == 0.0:
            continue
        j = weight_joints[i, m]
        dx, dy, dz = vx - rest_joints[j, 0], vy - rest_joints[j, 1], vz - rest_joints[j, 2]
        for k in range(len(ox)):
            ox[k] += w * (pos_k[j, 0, k] + glob_k[j, 0, 0, k] * dx + glob_k[j, 0, 1, k] * dy + glob_k[j, 0, 2, k] * dz)
            oy[k] += w * (pos_k[j, 1, k] + glob_k[j, 1, 0, k] * dx + glob_k[j, 1, 1, k] * dy + glob_k[j, 1, 2, k] * dz)
            oz[k] += w * (pos_k[j, 2, k] + glob_k[j, 2, 0, k] * dx + glob_k[j, 2, 1, k] * dy + glob_k[j, 2, 2, k] * dz)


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
    return _trilinear((-x if mirror_x else x) + origin[0], y + origin[1], z + origin[2], volume, lo, inv_res) < 0.0


@numba.njit(cache=True)
def _snap(go, hp, tr, rest_vertices, rest_joints, parents, weight_joints, weights, pose_dirs, level_cols, finger_of,
          depth, palm_a, palm_b, grid, planes, shift, hi, strides, inv_res, scales, shifts, normal_steps, band,
          reward_out, deeper, cap, w_deep, w_deeper, reach, rounds, volume, vol_lo, vol_inv_res, mirror_x,
          origin) -> None:
    """The snap's rounds (see the module docstring) on every grasp; updates hp [B,15,3] and tr [B,3] in place."""
    n_j, n_v = len(parents), len(rest_vertices)
    n_lvl, n_f = level_cols.shape
    n_k, n_m = len(scales), len(shifts) + len(normal_steps)
    edges = np.array([-cap, -deeper, -band, reward_out])
    deep = -w_deep - w_deeper
    table = np.array([CAP_SCORE + deep, deep, -w_deep, 1.0, 0.0])
    forbid, forbid_w = volume.shape[0] > 0, 1.0 + w_deep
    # the joints of every candidate pose; a vertex is posed and scored under all candidates in turn, so that the
    # grid cells it looks up stay in cache
    rot, glob, pos = np.empty((n_k, n_j, 3, 3)), np.empty((n_k, n_j, 3, 3)), np.empty((n_k, n_j, 3))
    v0, moves = np.empty((n_v, 3)), np.empty((n_m, 3))
    near = np.empty(n_v, np.int64)
    sums, over = np.empty((n_f, n_k)), np.empty((n_f, n_k), np.bool_)
    totals, capped = np.empty(n_m), np.empty(n_m, np.bool_)
    hp_k = np.empty((15, 3))
    glob_k, pos_k = np.empty((n_j, 3, 3, n_k)), np.empty((n_j, 3, n_k))
    ox, oy, oz = np.empty(n_k), np.empty(n_k), np.empty(n_k)
    blend = pose_dirs.shape[0] > 0
    for b in range(go.shape[0]):
        for _ in range(rounds):
            posed_vertices(go[b], hp[b], tr[b], rest_vertices, rest_joints, parents, weight_joints, weights, pose_dirs,
                           rot[0], glob[0], pos[0], v0)
            deepest, deepest_sd, n_near = 0, np.inf, 0
            for i in range(n_v):
                sd, _ = plane_signed(v0[i, 0], v0[i, 1], v0[i, 2], grid, planes, shift, hi, strides, inv_res)
                if sd < deepest_sd:
                    deepest, deepest_sd = i, sd
                if abs(sd) < reach:  # no candidate brings a vertex from farther into the band
                    near[n_near] = i
                    n_near += 1
            _, plane = plane_signed(v0[deepest, 0], v0[deepest, 1], v0[deepest, 2], grid, planes, shift, hi,
                                    strides, inv_res)
            d = v0[palm_b] - v0[palm_a]
            d /= max(np.sqrt((d * d).sum()), 1e-12)
            for m in range(len(shifts)):
                moves[m] = d * shifts[m]
            for m in range(len(normal_steps)):
                moves[len(shifts) + m] = planes[plane, :3] * normal_steps[m]
            # the palm: the best move of the whole hand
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
            best, best_total = 0, -np.inf
            for m in range(n_m):
                total = totals[m] - (CAP_PENALTY if capped[m] else 0.0)
                if total > best_total:
                    best, best_total = m, total
            tr[b] += moves[best]
            # the fingers, one level at a time: every finger's joint at the level scaled by each candidate
            for lvl in range(n_lvl):
                for k in range(n_k):
                    hp_k[:] = hp[b]
                    for f in range(n_f):
                        hp_k[level_cols[lvl, f]] *= scales[k]
                    _pose(go[b], hp_k, tr[b], rest_joints, parents, rot[k], glob[k], pos[k])
                    for j in range(n_j):
                        for r in range(3):
                            pos_k[j, r, k] = pos[k, j, r]
                            for c in range(3):
                                glob_k[j, r, c, k] = glob[k, j, r, c]
                sums[:], over[:] = 0.0, False
                for q in range(n_near):
                    i = near[q]
                    f = finger_of[lvl, i]
                    if depth[i] <= lvl or f < 0:
                        continue
                    if blend:
                        for k in range(n_k):
                            ox[k], oy[k], oz[k] = _vertex(i, rest_vertices, rest_joints, weight_joints, weights,
                                                          pose_dirs, rot[k], glob[k], pos[k])
                    else:
                        _vertex_candidates(i, rest_vertices, rest_joints, weight_joints, weights, glob_k, pos_k, ox,
                                           oy, oz)
                    for k in range(n_k):
                        s = _score(ox[k], oy[k], oz[k], grid, planes, shift, hi, strides, inv_res, table, edges)
                        if forbid and _inside(ox[k], oy[k], oz[k], volume, vol_lo, vol_inv_res, mirror_x, origin):
                            s -= forbid_w
                        sums[f, k] += s
                        over[f, k] |= s <= CAP_SCORE
                for f in range(n_f):
                    best, best_total = 0, -np.inf
                    for k in range(n_k):
                        total = sums[f, k] - (CAP_PENALTY if over[f, k] else 0.0)
                        if total > best_total:
                            best, best_total = k, total
                    hp[b, level_cols[lvl, f]] *= scales[best]
