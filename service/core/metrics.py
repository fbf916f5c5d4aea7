"""Quality metrics of grasps and reaches, exactly as DESIGN §7 defines them; shared by the API, eval and tests.

Signed distances are negative inside (see :mod:`service.core.geometry.sdf`). Inputs are numpy arrays (torch tensors are
accepted and converted), outputs plain floats or float arrays in the units named by each function.

* contact ratio — fraction of hand vertices with signed distance to the object ≤ 1 mm.
* penetration percentage — % of hand (or body) vertices with signed distance ≤ −1 mm.
* penetration volume — voxelise both meshes at 1 mm on one world-aligned grid (a voxel is occupied when its centre
  is inside), count voxels occupied by both; cm³.
* penetration depth — smallest translation of the hand along its approach direction that clears every hand–object
  penetration (no hand vertex inside), mm; and max depth = −min signed distance, mm.
* pose diversity — mean pairwise vertex distance after aligning all results at the same wrist position and palm
  orientation, cm.
* direction error — angle between requested and achieved direction, degrees.
* wrist error — distance between requested target and achieved wrist joint, cm.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike

from service.core.geometry.sdf import MeshSDF

CONTACT_THRESHOLD_M = 0.001
PENETRATION_THRESHOLD_M = 0.001
VOXEL_PITCH_M = 0.001


def _np(x: ArrayLike) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("direction vectors must be non-zero")
    return v / n


# ------------------------------------------------------------------------------------------------------------------
# From signed distances
# ------------------------------------------------------------------------------------------------------------------

def contact_ratio(signed_distances: ArrayLike, threshold: float = CONTACT_THRESHOLD_M) -> float:
    """Fraction of vertices whose signed distance to the object is ≤ ``threshold`` (1 mm); in [0, 1]."""
    sd = _np(signed_distances)
    return float(np.mean(sd <= threshold)) if sd.size else 0.0


def penetration_percentage(signed_distances: ArrayLike, threshold: float = PENETRATION_THRESHOLD_M) -> float:
    """Percentage of vertices whose signed distance is ≤ −``threshold`` (−1 mm); in [0, 100]."""
    sd = _np(signed_distances)
    return float(100.0 * np.mean(sd <= -threshold)) if sd.size else 0.0


def max_penetration_depth_mm(signed_distances: ArrayLike) -> float:
    """Deepest vertex penetration, −min(signed distance), in mm; 0 when nothing is inside."""
    sd = _np(signed_distances)
    return float(max(0.0, -sd.min()) * 1000.0) if sd.size else 0.0


# ------------------------------------------------------------------------------------------------------------------
# Penetration depth along the approach direction
# ------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DepthResult:
    """Penetration depth along a direction; ``converged`` is False when ``max_distance`` was hit first."""

    depth_mm: float
    iterations: int
    converged: bool


def penetration_depth_along(hand_vertices: ArrayLike, approach_direction: ArrayLike, object_sdf: MeshSDF, *,
                            tolerance: float = 1e-5, max_distance: float = 0.3,
                            max_iterations: int = 500) -> DepthResult:
    """Smallest t ≥ 0 such that no hand vertex + t·direction is inside the object, in mm (DESIGN §7).

    Conservative sphere tracing: while some vertices are inside, every one of them must still travel at least its
    |signed distance| before it can be outside, so stepping by the largest such distance never overshoots the first
    clearing translation. ``approach_direction`` points from the object towards where the hand comes from.
    """
    v = _np(hand_vertices).reshape(-1, 3)
    a = _unit(_np(approach_direction).reshape(3))
    t = 0.0
    # Signed distance is 1-Lipschitz: a vertex last seen outside with margin m at t0 cannot be inside before
    # t0 + m, so only vertices whose margin may have run out are evaluated again.
    margin = np.full(len(v), -np.inf)
    t_seen = np.zeros(len(v))
    for it in range(max_iterations):
        stale = margin - (t - t_seen) <= 0.0
        if stale.any():
            # capped distances never exceed the true ones, so steps and margins stay conservative
            margin[stale] = object_sdf.signed_distance(v[stale] + t * a, max_distance=0.02)
            t_seen[stale] = t
        inside = stale & (margin < 0.0)
        if not inside.any():
            return DepthResult(depth_mm=t * 1000.0, iterations=it, converged=True)
        step = float(-margin[inside].min())
        if step <= tolerance:
            return DepthResult(depth_mm=(t + step) * 1000.0, iterations=it + 1, converged=True)
        t += step
        if t > max_distance:
            return DepthResult(depth_mm=max_distance * 1000.0, iterations=it + 1, converged=False)
    return DepthResult(depth_mm=t * 1000.0, iterations=max_iterations, converged=False)


def penetration_depth_mm(hand_vertices: ArrayLike, approach_direction: ArrayLike, object_sdf: MeshSDF,
                         **kwargs: float) -> float:
    """The paper's penetration depth in mm (see :func:`penetration_depth_along`)."""
    return penetration_depth_along(hand_vertices, approach_direction, object_sdf, **kwargs).depth_mm


def penetration_exit_depth_mm(hand_vertices: ArrayLike, approach_direction: ArrayLike, object_sdf: MeshSDF, *,
                              tolerance: float = 1e-5, max_iterations: int = 500) -> float:
    """The most any vertex inside the object must travel along ``approach_direction`` to leave it, in mm: the lenient
    reading of the paper's depth, which resolves the penetrations the hand has and ignores what it would sweep into
    on the way (:func:`penetration_depth_along` counts those). Each inside vertex is sphere-traced on its own."""
    v = _np(hand_vertices).reshape(-1, 3)
    a = _unit(_np(approach_direction).reshape(3))
    sd = object_sdf.signed_distance(v, max_distance=0.02)
    idx = np.flatnonzero(sd < 0.0)
    if not len(idx):
        return 0.0
    t, d = np.zeros(len(idx)), sd[idx]
    for _ in range(max_iterations):
        going = d < -tolerance
        if not going.any():
            break
        t[going] -= d[going]
        d[going] = object_sdf.signed_distance(v[idx[going]] + t[going, None] * a, max_distance=0.02)
    return float(t.max() * 1000.0)


# ------------------------------------------------------------------------------------------------------------------
# Penetration volume by voxelisation
# ------------------------------------------------------------------------------------------------------------------

def _occupancy(sdf: MeshSDF, lo: np.ndarray, shape: tuple[int, int, int], pitch: float, block: int) -> np.ndarray:
    """Occupancy of the voxels lo + (i + 0.5)·pitch of a box; blocks whose centre is farther than their half-diagonal
    from the surface are filled from that one test, only blocks near the surface are tested voxel by voxel."""
    nb = [-(-s // block) for s in shape]
    bi = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), -1).reshape(-1, 3)
    bcentre = lo + (bi * block + block / 2.0) * pitch
    half_diag = np.sqrt(3.0) * block * pitch / 2.0
    sd = sdf.signed_distance(bcentre)
    full = (sd < -half_diag).reshape(nb)
    occ = full.repeat(block, 0).repeat(block, 1).repeat(block, 2)
    mixed = bi[np.abs(sd) <= half_diag]
    if len(mixed):
        offs = np.stack(np.meshgrid(*[np.arange(block)] * 3, indexing="ij"), -1).reshape(-1, 3)
        idx = (mixed[:, None, :] * block + offs[None]).reshape(-1, 3)
        inside = sdf.contains(lo + (idx + 0.5) * pitch)
        occ[idx[inside, 0], idx[inside, 1], idx[inside, 2]] = True
    return occ[: shape[0], : shape[1], : shape[2]]


def penetration_volume_cm3(hand_vertices: ArrayLike, hand_faces: ArrayLike, object_vertices: ArrayLike,
                           object_faces: ArrayLike, *,
                           pitch: float = VOXEL_PITCH_M, hand_sdf: MeshSDF | None = None,
                           object_sdf: MeshSDF | None = None, block: int = 4) -> float:
    """Volume shared by the voxelised hand and object (1 mm voxels on the world grid), in cm³.

    Use the closed hand mesh (wrist capped) when there is one; an open wrist is tolerated by the winding-number test.
    """
    hv, ov = _np(hand_vertices).reshape(-1, 3), _np(object_vertices).reshape(-1, 3)
    lo = np.maximum(hv.min(0), ov.min(0))
    hi = np.minimum(hv.max(0), ov.max(0))
    if np.any(hi <= lo):
        return 0.0
    lo_i = np.floor(lo / pitch).astype(np.int64)
    hi_i = np.ceil(hi / pitch).astype(np.int64)
    shape = tuple(int(s) for s in hi_i - lo_i)
    origin = lo_i * pitch
    obj = object_sdf if object_sdf is not None else MeshSDF(ov, object_faces)
    hand = hand_sdf if hand_sdf is not None else MeshSDF(hv, hand_faces)
    occ_obj = _occupancy(obj, origin, shape, pitch, block)
    if not occ_obj.any():
        return 0.0
    occ_hand = _occupancy(hand, origin, shape, pitch, block)
    return float((occ_obj & occ_hand).sum() * pitch**3 * 1e6)


# ------------------------------------------------------------------------------------------------------------------
# Diversity, directions, wrists
# ------------------------------------------------------------------------------------------------------------------

def pose_diversity_cm(vertices: ArrayLike, wrist_positions: ArrayLike, palm_rotations: ArrayLike) -> float:
    """Mean pairwise per-vertex distance (cm) after mapping each result to its own wrist/palm frame.

    vertices [N, V, 3]; wrist_positions [N, 3]; palm_rotations [N, 3, 3] (e.g. MANO global orientation, mapping the
    canonical hand to the world). Each result is expressed as Rᵀ(v − wrist), so rigid placement does not count.
    """
    v = _np(vertices)
    w = _np(wrist_positions).reshape(len(v), 1, 3)
    r = _np(palm_rotations).reshape(len(v), 3, 3)
    canon = np.einsum("nvi,nij->nvj", v - w, r)  # row-vector form of Rᵀ(v − w)
    n = len(canon)
    if n < 2:
        return 0.0
    total, count = 0.0, 0
    for i in range(n - 1):
        d = np.linalg.norm(canon[i + 1:] - canon[i], axis=-1).mean(-1)
        total += float(d.sum())
        count += len(d)
    return total / count * 100.0


def palm_direction_frames(palm_directions: ArrayLike) -> np.ndarray:
    """Rotations [N, 3, 3] taking +z to each unit palm direction [N, 3] by the shortest arc: a palm frame that fixes
    the palm direction only, leaving the roll about it free (for :func:`pose_diversity_cm`'s palm-direction variant)."""
    d = _unit(_np(palm_directions).reshape(-1, 3))
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, d), d @ z  # z → d: axis z × d, cos = d·z
    k = np.zeros((len(d), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    k -= np.transpose(k, (0, 2, 1))
    opposite = c < -1.0 + 1e-9
    out = np.eye(3) + k + k @ k / np.maximum(1.0 + c, 1e-9)[:, None, None]
    out[opposite] = np.diag([1.0, -1.0, -1.0])  # d = −z: a half turn about x
    return out


def direction_error_deg(requested: ArrayLike, achieved: ArrayLike) -> np.ndarray | float:
    """Angle in degrees between requested and achieved directions ([3] → float, [N, 3] → [N]); unnormalised OK."""
    a, b = _unit(_np(requested)), _unit(_np(achieved))
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = (a * b).sum(-1)
    ang = np.degrees(np.arctan2(cross, dot))
    return float(ang) if np.ndim(ang) == 0 else ang


def wrist_error_cm(target: ArrayLike, achieved_wrist: ArrayLike) -> np.ndarray | float:
    """Distance between the requested target and the achieved wrist joint in cm ([3] → float, [N, 3] → [N])."""
    d = np.linalg.norm(_np(target) - _np(achieved_wrist), axis=-1) * 100.0
    return float(d) if np.ndim(d) == 0 else d


def summarize(values: ArrayLike) -> dict[str, float]:
    """Mean, median, 90th percentile and count of a list of per-sample figures, for eval tables."""
    x = _np(values).ravel()
    if x.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p90": float("nan"), "n": 0}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "p90": float(np.percentile(x, 90)),
            "n": int(x.size)}


# ------------------------------------------------------------------------------------------------------------------
# One call for a hand against an object
# ------------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HandObjectMetrics:
    """The per-grasp figures of DESIGN §7 (volume only when hand faces are given)."""

    contact_ratio: float
    penetration_percent: float
    max_depth_mm: float
    penetration_depth_mm: float
    penetration_volume_cm3: float | None
    sdf_method: str

    def as_dict(self) -> dict:
        """JSON-ready dict."""
        return asdict(self)


def hand_object_metrics(hand_vertices: ArrayLike, approach_direction: ArrayLike, object_sdf: MeshSDF, *,
                        hand_faces: ArrayLike | None = None,
                        with_volume: bool = False) -> HandObjectMetrics:
    """Contact ratio, penetration %, max depth and depth along the approach direction (and optionally volume)."""
    v = _np(hand_vertices).reshape(-1, 3)
    sd = object_sdf.signed_distance(v)
    volume = None
    if with_volume:
        if hand_faces is None:
            raise ValueError("penetration volume needs the hand faces")
        ov = np.asarray(object_sdf.mesh.vertices)
        volume = penetration_volume_cm3(v, hand_faces, ov, np.asarray(object_sdf.mesh.faces), object_sdf=object_sdf)
    depth = penetration_depth_mm(v, approach_direction, object_sdf) if (sd < 0).any() else 0.0
    return HandObjectMetrics(contact_ratio=contact_ratio(sd), penetration_percent=penetration_percentage(sd),
                             max_depth_mm=max_penetration_depth_mm(sd), penetration_depth_mm=depth,
                             penetration_volume_cm3=volume, sdf_method=object_sdf.report.method)
