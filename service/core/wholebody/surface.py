"""The object's exact, differentiable near-surface signed distance, for the hand-contact stage."""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np
import torch
import trimesh

from service.core.geometry.triangles import closest_offsets, region_constants

# a signed distance (m) of points [..., 3], differentiable in them: an ObjectSurface or a ReceptacleDistanceField
Field = Callable[[torch.Tensor], torch.Tensor]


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
    ``grid`` (values that far out only steer attraction); without a grid they read ``near_m``."""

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
        self._tri_constants = region_constants(torch.as_tensor(tris, dtype=torch.float32))  # [12, T]
        self._normals = torch.as_tensor(np.array(mesh.face_normals), dtype=torch.float32)
        self.grid, self.k, self.near_m, self.requery_m = grid, min(int(k), len(tris)), float(near_m), float(requery_m)
        self.keep = min(int(keep), self.k)
        self.reference = reference
        self.metric = metric  # the metrics' signed distance within a few mm (numpy, m), for :func:`snap_hand`
        self._offset: torch.Tensor | None = None
        self._cand: torch.Tensor | None = None  # [P, k] candidate faces of each (flattened) point
        self._ref: torch.Tensor | None = None  # [P, 3] where each point was looked up
        self._near: torch.Tensor | None = None  # [P] bool: within reach of the surface there
        self._tol2: torch.Tensor | None = None  # [P] squared distance a point may move before it is looked up again
        self.lookups = 0  # points looked up so far (for tests and figures)

    def fresh(self) -> ObjectSurface:
        """A copy that shares the geometry and has no lookups yet (one per optimisation run: a cached surface is
        never queried itself, so concurrent runs do not share state)."""
        out = copy.copy(self)
        out._cand = out._ref = out._near = out._tol2 = out._offset = None
        out.lookups = 0
        return out

    def _lookup(self, q: torch.Tensor, rows: torch.Tensor | None) -> None:
        pts = q if rows is None else q[rows]
        p64 = pts.double().numpy()
        d0, i0 = self._tree.query(p64, k=1)
        d0 = torch.as_tensor(np.asarray(d0, dtype=np.float32).reshape(len(pts)))
        slack = d0 - (self.near_m + self._reach)
        near = slack <= 0
        idx = torch.as_tensor(np.asarray(i0, dtype=np.int64).reshape(len(pts), 1)).repeat(1, self.k)
        sel = torch.nonzero(near).reshape(-1)
        if len(sel):
            _, ik = self._tree.query(p64[sel.numpy()], k=self.k)
            idx[sel] = torch.as_tensor(np.asarray(ik, dtype=np.int64).reshape(len(sel), self.k))
        if self.keep < self.k and len(sel):  # of the near points' candidates, keep the ones truly nearest now
            with torch.no_grad():
                order = (self._offsets_to(pts[sel], idx[sel]) ** 2).sum(-1).argsort(1)[:, :self.keep]
            idx[sel, :self.keep] = torch.gather(idx[sel], 1, order)
        idx = idx[:, :self.keep].contiguous()
        # a far point need not be looked up until it may have come within reach
        tol2 = torch.clamp_min(0.5 * slack, self.requery_m) ** 2
        self.lookups += len(pts)
        if rows is None:
            self._cand, self._ref, self._near, self._tol2 = idx, pts.clone(), near, tol2
        else:
            self._cand[rows], self._ref[rows], self._near[rows], self._tol2[rows] = idx, pts, near, tol2

    def calibrate(self, points: torch.Tensor) -> None:
        """Make later calls agree with ``reference`` (the distances results are measured with) at these points:
        each point's difference, reference − exact, is added to its value from now on (no-op without one)."""
        if self.reference is None:
            return
        p = points.detach()
        with torch.no_grad():
            self._offset = None
            own = self(p).reshape(-1)
        ref = torch.as_tensor(self.reference(p.reshape(-1, 3).double().numpy()), dtype=own.dtype).reshape(-1)
        self._offset = ref - own

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        shape = points.shape[:-1]
        flat = points.reshape(-1, 3)
        q = flat.detach().float()
        if self._cand is None or self._cand.shape[0] != len(q):
            self._lookup(q, None)
        else:
            moved = torch.nonzero(((q - self._ref) ** 2).sum(-1) > self._tol2).reshape(-1)
            if len(moved):
                self._lookup(q, moved)
        rows = torch.nonzero(self._near).reshape(-1)
        out = (self.grid(flat) if self.grid is not None
               else torch.full((len(q),), self.near_m, dtype=points.dtype))
        if len(rows) == 0:
            return self._offsets(out).reshape(shape)
        qn, cand = q[rows], self._cand[rows]
        with torch.no_grad():
            diff_k = self._offsets_to(qn, cand)  # [M, k, 3]: p − c, c the nearest point of each candidate
            dist_k = diff_k.norm(dim=-1)
            dot_k = (diff_k * self._normals[cand]).sum(-1)
            # the nearest triangle; where several share the nearest point (an edge or a vertex), the one that
            # faces the point most squarely decides the sign (a single face's normal can mislead at a vertex)
            tie = dist_k <= dist_k.min(1, keepdim=True).values + 1e-7
            j = torch.where(tie, dot_k.abs(), torch.full_like(dot_k, -1.0)).argmax(1)
            r = torch.arange(len(qn))
            c, n, dist = qn - diff_k[r, j], self._normals[cand[r, j]], dist_k[r, j]
            sign = torch.where(dot_k[r, j] < 0, -1.0, 1.0)
            # unit direction of growing signed distance: from c to p (outside) or p to c (inside); n on the face
            u = torch.where((dist > 1e-7)[:, None], sign[:, None] * (qn - c) / dist.clamp_min(1e-12)[:, None], n)
            inside_reach = dist <= self.near_m
        d = ((flat[rows] - c.to(points.dtype)) * u.to(points.dtype)).sum(-1)  # = s·|p − c|, gradient u
        keep = rows[inside_reach]
        return self._offsets(out.index_put((keep,), d[inside_reach])).reshape(shape)

    def _offsets_to(self, points: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
        """p − c [M, k, 3] for points [M, 3] and their candidate faces [M, k], c the nearest point on each."""
        p = points[:, None]
        dx, dy, dz, _ = closest_offsets((p[..., 0], p[..., 1], p[..., 2]), self._tri_constants[:, faces].unbind(0))
        return torch.stack([dx, dy, dz], -1)

    def _offsets(self, d: torch.Tensor) -> torch.Tensor:
        if self._offset is None or self._offset.shape != d.shape:
            return d
        return d + self._offset.to(d.dtype)
