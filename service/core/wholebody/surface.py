"""The object's exact, differentiable near-surface signed distance, for the hand-contact stage."""

from __future__ import annotations

import copy
from collections.abc import Callable

import numba
import numpy as np
import torch
import trimesh

from service.core.geometry.triangles import triangle_offset

# a signed distance (m) of points [..., 3], differentiable in them: an ObjectSurface or a ReceptacleDistanceField
Field = Callable[[torch.Tensor], torch.Tensor]


def field_value_and_gradient(field: Field, points: np.ndarray, dtype: torch.dtype = torch.float64
                             ) -> tuple[np.ndarray, np.ndarray]:
    """A field's values [P] and gradients [P, 3] at points [P, 3] (float64 arrays): by its own compiled
    ``distance_gradient`` or ``value_and_gradient`` where it has one, else by autograd on points of ``dtype``."""
    fn = getattr(field, "distance_gradient", None) or getattr(field, "value_and_gradient", None)
    if fn is not None:
        return fn(points)
    x = torch.as_tensor(np.asarray(points), dtype=dtype).requires_grad_(True)
    with torch.enable_grad():
        v = field(x)
        (g,) = torch.autograd.grad(v.sum(), x)
    return v.detach().double().numpy().copy(), g.double().numpy().copy()


class ObjectSurface:
    """Exact signed distance to the object near its surface, differentiable, for the contact stage.

    Each query point keeps ``keep`` candidate triangles: where it was last looked up, the truly nearest of the ``k``
    triangles with the nearest centroids; a point that has moved more than ``requery_m`` since is looked up again
    at the next call.
    Each call finds the nearest point c on the candidates and returns s·|p − c|, s the sign of (p − c)·n of the
    nearest triangle (of the ones sharing that nearest point, the one facing p most squarely), for a consistently
    oriented closed mesh. The gradient is the unit vector from c to p (the nearest point's own motion does not
    change the distance to first order), so thin walls, rims and stems — where a grid of a few millimetres blurs
    both sides together — are as exact as flat faces. Points farther than ``near_m`` from every candidate use
    ``grid`` (values that far out only steer attraction); without a grid they read ``near_m``. The per-point work
    is compiled (:func:`surface_distances`, float64); :meth:`distance_gradient` gives values and gradients without
    autograd, calling the surface differentiates through them."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray,
                 grid: Field | None = None, *, k: int = 16, keep: int = 4,
                 near_m: float = 0.006, requery_m: float = 0.0005,
                 reference: Callable[[np.ndarray], np.ndarray] | None = None,
                 metric: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        from scipy.spatial import cKDTree

        mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64),
                               process=False)
        tris = np.array(mesh.triangles, dtype=np.float64)  # a copy: trimesh's cached arrays are read-only
        self._tree = cKDTree(tris.mean(1))
        # a centroid is at most the longest centroid-to-corner distance from any point of its triangle
        self._reach = float(np.linalg.norm(tris - tris.mean(1, keepdims=True), axis=-1).max())
        self._tris = np.ascontiguousarray(tris)
        self._normals = np.ascontiguousarray(np.array(mesh.face_normals, dtype=np.float64))
        self.grid, self.k, self.near_m, self.requery_m = grid, min(int(k), len(tris)), float(near_m), float(requery_m)
        self.keep = min(int(keep), self.k)
        self.reference = reference
        self.metric = metric  # the metrics' signed distance within a few mm (numpy, m), for :func:`snap_hand`
        self._offset: np.ndarray | None = None
        self._cand: np.ndarray | None = None  # [P, keep] candidate faces of each (flattened) point
        self._ref: np.ndarray | None = None  # [P, 3] where each point was looked up
        self._near: np.ndarray | None = None  # [P] bool: within reach of the surface there
        self._tol2: np.ndarray | None = None  # [P] squared distance a point may move before it is looked up again
        self.lookups = 0  # points looked up so far (for tests and figures)

    def fresh(self) -> ObjectSurface:
        """A copy that shares the geometry and has no lookups yet (one per optimisation run: a cached surface is
        never queried itself, so concurrent runs do not share state)."""
        out = copy.copy(self)
        out._cand = out._ref = out._near = out._tol2 = out._offset = None
        out.lookups = 0
        return out

    def _lookup(self, q: np.ndarray, rows: np.ndarray | None) -> None:
        pts = q if rows is None else q[rows]
        d0, i0 = self._tree.query(pts, k=1)
        slack = np.asarray(d0, dtype=np.float64).reshape(len(pts)) - (self.near_m + self._reach)
        near = slack <= 0
        idx = np.repeat(np.asarray(i0, dtype=np.int64).reshape(len(pts), 1), self.keep, 1)
        sel = np.flatnonzero(near)
        if len(sel):
            _, ik = self._tree.query(pts[sel], k=self.k)
            ik = np.ascontiguousarray(np.asarray(ik, dtype=np.int64).reshape(len(sel), self.k))
            if self.keep < self.k:  # of the near points' candidates, keep the ones truly nearest now
                ik = nearest_candidates(np.ascontiguousarray(pts[sel]), ik, self._tris, self.keep)
            idx[sel] = ik[:, :self.keep]
        # a far point need not be looked up until it may have come within reach
        tol2 = np.maximum(0.5 * slack, self.requery_m) ** 2
        self.lookups += len(pts)
        if rows is None:
            self._cand, self._ref, self._near, self._tol2 = idx, pts.copy(), near, tol2
        else:
            self._cand[rows], self._ref[rows], self._near[rows], self._tol2[rows] = idx, pts, near, tol2

    def calibrate(self, points: torch.Tensor) -> None:
        """Make later calls agree with ``reference`` (the distances results are measured with) at these points:
        each point's difference, reference − exact, is added to its value from now on (no-op without one)."""
        if self.reference is None:
            return
        p = points.detach().reshape(-1, 3).double().numpy()
        self._offset = None
        own, _ = self.distance_gradient(p)
        self._offset = np.asarray(self.reference(p), dtype=np.float64).reshape(-1) - own

    def distance_gradient(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances [P] (m, float64) of points [P, 3] and their gradients [P, 3]."""
        q = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        if self._cand is None or self._cand.shape[0] != len(q):
            self._lookup(q, None)
        else:
            moved = np.flatnonzero(((q - self._ref) ** 2).sum(-1) > self._tol2)
            if len(moved):
                self._lookup(q, moved)
        if self.grid is not None:
            d, g = field_value_and_gradient(self.grid, q)
        else:
            d, g = np.full(len(q), self.near_m), np.zeros((len(q), 3))
        rows = np.flatnonzero(self._near)
        if len(rows):
            surface_distances(q, rows, self._cand, self._tris, self._normals, self.near_m, d, g)
        if self._offset is not None and self._offset.shape == d.shape:
            d = d + self._offset
        return d, g

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        return _SurfaceDistance.apply(points, self)


class _SurfaceDistance(torch.autograd.Function):
    """An :class:`ObjectSurface`'s distances of points [..., 3] → [...], differentiable through its gradients."""

    @staticmethod
    def forward(ctx, points: torch.Tensor, surface: ObjectSurface) -> torch.Tensor:
        d, g = surface.distance_gradient(points.detach().reshape(-1, 3).double().cpu().numpy())
        ctx.save_for_backward(torch.as_tensor(g, dtype=points.dtype).reshape(points.shape))
        return torch.as_tensor(d, dtype=points.dtype).reshape(points.shape[:-1])

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (g,) = ctx.saved_tensors
        return grad[..., None] * g, None


@numba.njit(cache=True)
def nearest_candidates(points: np.ndarray, candidates: np.ndarray, tris: np.ndarray, keep: int) -> np.ndarray:
    """Of each point's candidate triangles [P, k], the ``keep`` nearest to it, nearest first → [P, keep]."""
    k = candidates.shape[1]
    out = np.empty((points.shape[0], keep), dtype=np.int64)
    d2 = np.empty(k)
    for i in range(points.shape[0]):
        for j in range(k):
            dx, dy, dz = triangle_offset(points[i, 0], points[i, 1], points[i, 2], tris, candidates[i, j])
            d2[j] = dx * dx + dy * dy + dz * dz
        order = np.argsort(d2, kind="mergesort")
        for j in range(keep):
            out[i, j] = candidates[i, order[j]]
    return out


@numba.njit(cache=True)
def surface_distances(points: np.ndarray, rows: np.ndarray, candidates: np.ndarray, tris: np.ndarray,
                      normals: np.ndarray, near_m: float, d: np.ndarray, g: np.ndarray) -> None:
    """For each point in ``rows`` whose nearest candidate triangle lies within ``near_m``: its signed distance into
    d and its gradient into g (see :class:`ObjectSurface`). Of candidates sharing the nearest point (within 1e-7 m),
    the one whose normal the offset follows most squarely decides the sign."""
    k = candidates.shape[1]
    off = np.empty((k, 3))
    dist = np.empty(k)
    dots = np.empty(k)
    for r in rows:
        px, py, pz = points[r, 0], points[r, 1], points[r, 2]
        best = np.inf
        for j in range(k):
            f = candidates[r, j]
            dx, dy, dz = triangle_offset(px, py, pz, tris, f)
            off[j, 0], off[j, 1], off[j, 2] = dx, dy, dz
            dist[j] = np.sqrt(dx * dx + dy * dy + dz * dz)
            dots[j] = dx * normals[f, 0] + dy * normals[f, 1] + dz * normals[f, 2]
            best = min(best, dist[j])
        pick, square = 0, -1.0
        for j in range(k):
            if dist[j] <= best + 1e-7 and abs(dots[j]) > square:
                pick, square = j, abs(dots[j])
        dj = dist[pick]
        if dj > near_m:
            continue
        sign = -1.0 if dots[pick] < 0 else 1.0
        f = candidates[r, pick]
        if dj > 1e-7:
            ux, uy, uz = sign * off[pick, 0] / dj, sign * off[pick, 1] / dj, sign * off[pick, 2] / dj
        else:
            ux, uy, uz = normals[f, 0], normals[f, 1], normals[f, 2]
        d[r] = off[pick, 0] * ux + off[pick, 1] * uy + off[pick, 2] * uz
        g[r, 0], g[r, 1], g[r, 2] = ux, uy, uz


