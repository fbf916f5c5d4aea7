"""Signed distance of query points to a triangle mesh that stays sensible when the mesh is not watertight.

Magnitude: exact Euclidean distance to the nearest point of the surface (point–triangle distance, vectorised in
torch). Sign: the **generalised winding number** w(p) = Σ Ω_t(p) / 4π over triangles t (solid angles, Van
Oosterom–Strackee); p is inside where w > 0.5. For a closed, outward-oriented mesh w is exactly 1 inside and 0
outside; for meshes with holes, cracks or duplicated sheets it degrades gracefully (a small hole moves w only near
the hole), which ray-parity tests do not. Negative inside (DESIGN §7).

Speed: triangles are grouped into spatially coherent clusters (Morton order of centroids, ``cluster_size`` each).
A cluster far from p (distance > ``beta`` × its radius) contributes its dipole term — area-weighted normal sum over
distance² — to w (the first-order term of Barill et al.'s fast winding numbers); near clusters are summed exactly.
For distances, a cluster is only visited when its bounding sphere can hold a point closer than p's nearest vertex.

Orientation is repaired when cheap (inconsistent winding fixed, inverted meshes flipped) and every repair, plus
whether the mesh was watertight, is reported in :class:`SDFReport` so API responses can say what was used.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

_EPS = 1e-20


@dataclass(frozen=True)
class SDFReport:
    """How signed distances of a mesh are computed, for API responses and logs."""

    method: str  # "winding_number" (exact) or "fast_winding_number" (far clusters by dipole approximation)
    watertight: bool
    winding_consistent: bool
    repairs: tuple[str, ...] = field(default_factory=tuple)
    n_faces: int = 0

    def as_dict(self) -> dict:
        """JSON-ready dict."""
        d = asdict(self)
        d["repairs"] = list(self.repairs)
        return d


def _morton_codes(points: np.ndarray, bits: int = 10) -> np.ndarray:
    lo, hi = points.min(0), points.max(0)
    q = ((points - lo) / np.maximum(hi - lo, 1e-12) * (2**bits - 1)).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for b in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b + (2 - axis))
    return code


def _point_triangle_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Exact distance from points p to triangles (a, b, c), all broadcastable [..., 3] (Ericson's region tests)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def safe(x: torch.Tensor) -> torch.Tensor:
        return torch.where(x.abs() < _EPS, torch.full_like(x, _EPS), x)

    denom = safe(va + vb + vc)
    v_face, w_face = vb / denom, vc / denom
    closest = a + ab * v_face[..., None] + ac * w_face[..., None]
    # Later assignments have priority; the order mirrors the if-chain of the reference algorithm reversed.
    bc_w = (d4 - d3) / safe((d4 - d3) + (d5 - d6))
    closest = torch.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[..., None], b + (c - b) * bc_w[..., None],
                          closest)
    ac_w = d2 / safe(d2 - d6)
    closest = torch.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[..., None], a + ac * ac_w[..., None], closest)
    closest = torch.where(((d6 >= 0) & (d5 <= d6))[..., None], c, closest)
    ab_v = d1 / safe(d1 - d3)
    closest = torch.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[..., None], a + ab * ab_v[..., None], closest)
    closest = torch.where(((d3 >= 0) & (d4 <= d3))[..., None], b, closest)
    closest = torch.where(((d1 <= 0) & (d2 <= 0))[..., None], a, closest)
    return (p - closest).norm(dim=-1)


def _solid_angle(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Signed solid angle of triangles (a, b, c) seen from p (Van Oosterom–Strackee), broadcastable [..., 3]."""
    x, y, z = a - p, b - p, c - p
    lx, ly, lz = x.norm(dim=-1), y.norm(dim=-1), z.norm(dim=-1)
    num = (x * torch.linalg.cross(y, z, dim=-1)).sum(-1)
    den = lx * ly * lz + (x * y).sum(-1) * lz + (x * z).sum(-1) * ly + (y * z).sum(-1) * lx
    return 2.0 * torch.atan2(num, den)


class MeshSDF:
    """Signed distances, winding numbers and inside tests against one mesh; build once, query many times."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, cluster_size: int = 8, beta: float = 2.5,
                 repair: bool = True, exact: bool = False, chunk: int = 1024) -> None:
        mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64),
                               process=True)
        if len(mesh.faces) == 0:
            raise ValueError("mesh has no faces")
        watertight = bool(mesh.is_watertight)
        consistent = bool(mesh.is_winding_consistent)
        repairs: list[str] = []
        if repair:
            if not consistent:
                trimesh.repair.fix_winding(mesh)
                repairs.append("fix_winding")
            if float(mesh.volume) < 0:  # signed volume; for open meshes a good orientation vote
                mesh.invert()
                repairs.append("invert")
        self.mesh = mesh
        self.beta = float(beta)
        self.chunk = int(chunk)
        self._vertex_tree = cKDTree(mesh.vertices)
        tris = np.asarray(mesh.triangles, dtype=np.float64)  # [F, 3, 3]
        n_faces = len(tris)
        s = max(1, min(int(cluster_size), n_faces))
        if exact:
            s = n_faces  # one cluster holding every triangle → never far → exact sums
        order = np.argsort(_morton_codes(tris.mean(1)), kind="stable")
        tris = tris[order]
        k = math.ceil(n_faces / s)
        pad = k * s - n_faces
        mask = np.ones(k * s, dtype=bool)
        if pad:
            tris = np.concatenate([tris, np.repeat(tris[-1:], pad, axis=0)])
            mask[n_faces:] = False
        tris = tris.reshape(k, s, 3, 3)
        mask = mask.reshape(k, s)
        cross = np.cross(tris[:, :, 1] - tris[:, :, 0], tris[:, :, 2] - tris[:, :, 0]) * 0.5 * mask[..., None]
        area = np.linalg.norm(cross, axis=-1)
        centroid = tris.mean(2)
        w = np.where(area.sum(1, keepdims=True) > 0, area, mask.astype(float))
        center = (centroid * w[..., None]).sum(1) / np.maximum(w.sum(1), 1e-30)[:, None]
        radius = np.linalg.norm(tris - center[:, None, None, :], axis=-1).reshape(k, -1).max(1)
        self._tris = torch.from_numpy(tris)
        self._mask = torch.from_numpy(mask)
        self._center = torch.from_numpy(center)
        self._radius = torch.from_numpy(radius)
        self._normal_sum = torch.from_numpy(cross.sum(1))
        self.report = SDFReport(method="winding_number" if exact or k == 1 else "fast_winding_number",
                                watertight=watertight, winding_consistent=consistent, repairs=tuple(repairs),
                                n_faces=n_faces)

    # -- queries ------------------------------------------------------------------------------------------------

    def _pair_step(self) -> int:
        # (point, cluster) pairs per batch, so one batch touches about 2^17 triangles
        return max(1, (1 << 17) // self._tris.shape[1])

    def _cluster_distance(self, p: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        # exact distance of points p [m, 3] to the nearest triangle of clusters k [m]
        out = torch.empty(len(k), dtype=torch.float64)
        step = self._pair_step()
        for s in range(0, len(k), step):
            t = self._tris[k[s:s + step]]
            d = _point_triangle_distance(p[s:s + step, None], t[:, :, 0], t[:, :, 1], t[:, :, 2])
            out[s:s + step] = torch.where(self._mask[k[s:s + step]], d, torch.full_like(d, math.inf)).amin(1)
        return out

    def _pairs(self, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        qi, ki = torch.nonzero(mask, as_tuple=True)
        return qi, ki

    def winding_number(self, points: np.ndarray) -> np.ndarray:
        """Generalised winding number of each point [N, 3] → [N] (≈1 inside, ≈0 outside)."""
        p_all = torch.as_tensor(np.asarray(points, dtype=np.float64))
        out = torch.zeros(len(p_all), dtype=torch.float64)
        for start in range(0, len(p_all), self.chunk):
            p = p_all[start:start + self.chunk]
            diff = self._center[None] - p[:, None]  # [q, K, 3]
            dist = diff.norm(dim=-1)
            far = dist > self.beta * self._radius[None]
            dip = (self._normal_sum[None] * diff).sum(-1) / dist.clamp_min(1e-12) ** 3
            w = torch.where(far, dip, torch.zeros_like(dip)).sum(1) / (4 * math.pi)
            qi, ki = self._pairs(~far)
            step = self._pair_step()
            for s in range(0, len(qi), step):
                q, k = qi[s:s + step], ki[s:s + step]
                t = self._tris[k]  # [m, S, 3, 3]
                om = _solid_angle(p[q][:, None], t[:, :, 0], t[:, :, 1], t[:, :, 2])
                om = (om * self._mask[k]).sum(1) / (4 * math.pi)
                w.index_add_(0, q, om)
            out[start:start + len(p)] = w
        return out.numpy()

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Inside test by winding number > 0.5 → bool [N]."""
        return self.winding_number(points) > 0.5

    def unsigned_distance(self, points: np.ndarray) -> np.ndarray:
        """Exact distance of each point [N, 3] to the nearest point of the surface → [N]."""
        pts = np.asarray(points, dtype=np.float64)
        ub_np, _ = self._vertex_tree.query(pts, k=1)  # a vertex is on the surface: an upper bound
        p_all = torch.as_tensor(pts)
        ub_all = torch.as_tensor(ub_np) * (1 + 1e-9) + 1e-12
        out = torch.empty(len(p_all), dtype=torch.float64)
        for start in range(0, len(p_all), self.chunk):
            p = p_all[start:start + self.chunk]
            ub = ub_all[start:start + self.chunk]
            dist = (self._center[None] - p[:, None]).norm(dim=-1)
            lower = dist - self._radius[None]
            # tighten the bound with the exact distance to the most promising cluster
            first = lower.argmin(1)
            best = torch.minimum(ub, self._cluster_distance(p, first))
            qi, ki = self._pairs(lower <= best[:, None] * (1 + 1e-9) + 1e-12)
            best.scatter_reduce_(0, qi, self._cluster_distance(p[qi], ki), reduce="amin")
            out[start:start + len(p)] = best
        return out.numpy()

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance [N]: negative inside (winding number > 0.5), positive outside."""
        d = self.unsigned_distance(points)
        return np.where(self.contains(points), -d, d)


def signed_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    **kwargs) -> tuple[np.ndarray, SDFReport]:
    """One-shot signed distance of ``points`` to the mesh (negative inside) and the report of how it was computed."""
    sdf = MeshSDF(vertices, faces, **kwargs)
    return sdf.signed_distance(points), sdf.report
