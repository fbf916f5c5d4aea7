"""Signed distance of query points to a triangle mesh that stays sensible when the mesh is not watertight.

Magnitude: the exact distance to the nearest point of the surface (:mod:`service.core.geometry.triangles`). Sign: the
**generalised winding number** w(p) = Σ Ω_t(p) / 4π (solid angles, Van Oosterom–Strackee), inside where w > 0.5; it
degrades gracefully on holes, cracks and duplicated sheets, where ray parity does not. Negative inside (DESIGN §7).
Triangles are grouped in a two-level hierarchy of compact clusters: far clusters contribute their dipole term (Barill
et al.'s fast winding numbers) and are skipped by the distance search. Watertight meshes default to Embree ray
parity (exact there, far cheaper), the winding number deciding where the ray's two directions disagree and where
closed parts overlap. :func:`boundary_sides` tells which surface samples bound the solid this test defines. Orientation
is repaired when cheap (inconsistent winding fixed, inverted meshes flipped); repairs and watertightness are
reported in :class:`SDFReport`. Why: ``docs/decisions/sdf-sign.md``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numba
import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from service.core.geometry.mesh import part_labels
from service.core.geometry.triangles import point_triangle_distance
from service.core.parallel import run_chunks

RAY_DIRECTION = np.array([0.4395064455, 0.617598629942, 0.652231566745])  # trimesh's: along no axis or diagonal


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


@numba.njit(cache=True, nogil=True)
def _solid_angle(px: float, py: float, pz: float, tc: np.ndarray, k: int, s: int) -> float:
    """Signed solid angle of triangle ``(k, s)`` of the component-major constants ``tc`` [12, K, S] seen from p
    (Van Oosterom–Strackee)."""
    x0, x1, x2 = tc[0, k, s] - px, tc[1, k, s] - py, tc[2, k, s] - pz
    y0, y1, y2 = x0 + tc[3, k, s], x1 + tc[4, k, s], x2 + tc[5, k, s]
    z0, z1, z2 = x0 + tc[6, k, s], x1 + tc[7, k, s], x2 + tc[8, k, s]
    lx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    ly = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    lz = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
    num = x0 * (y1 * z2 - y2 * z1) + x1 * (y2 * z0 - y0 * z2) + x2 * (y0 * z1 - y1 * z0)
    den = (lx * ly * lz + (x0 * y0 + x1 * y1 + x2 * y2) * lz + (x0 * z0 + x1 * z1 + x2 * z2) * ly
           + (y0 * z0 + y1 * z1 + y2 * z2) * lx)
    return 2.0 * math.atan2(num, den)


@numba.njit(cache=True, nogil=True)
def _winding_numbers(points: np.ndarray, g_center: np.ndarray, g_radius: np.ndarray, g_normal: np.ndarray,
                     center: np.ndarray, radius: np.ndarray, normal_sum: np.ndarray, tc: np.ndarray,
                     mask: np.ndarray, per_group: int, beta: float) -> np.ndarray:
    """Fast winding numbers [N] of points [N, 3]: a group (or, inside a near group, a cluster) farther than ``beta`` ×
    its radius adds its dipole term n·(c − p)/|c − p|³, a near cluster the exact solid angles of its triangles."""
    four_pi = 4.0 * math.pi
    n_clusters, size = mask.shape
    out = np.empty(len(points))
    for q in range(len(points)):
        px, py, pz = points[q, 0], points[q, 1], points[q, 2]
        w = 0.0
        for g in range(len(g_radius)):
            cx, cy, cz = g_center[g, 0] - px, g_center[g, 1] - py, g_center[g, 2] - pz
            dist = math.sqrt(cx * cx + cy * cy + cz * cz)
            if dist > beta * g_radius[g]:
                w += (g_normal[g, 0] * cx + g_normal[g, 1] * cy + g_normal[g, 2] * cz) / max(dist, 1e-12) ** 3
                continue
            for k in range(g * per_group, min((g + 1) * per_group, n_clusters)):
                cx, cy, cz = center[k, 0] - px, center[k, 1] - py, center[k, 2] - pz
                dist = math.sqrt(cx * cx + cy * cy + cz * cz)
                if dist > beta * radius[k]:
                    w += (normal_sum[k, 0] * cx + normal_sum[k, 1] * cy + normal_sum[k, 2] * cz) / max(dist, 1e-12) ** 3
                    continue
                for s in range(size):
                    if mask[k, s]:
                        w += _solid_angle(px, py, pz, tc, k, s)
        out[q] = w / four_pi
    return out


def _kd_leaves(points: np.ndarray, size: int) -> np.ndarray:
    """Split points into leaves of ``size`` by repeated median cuts along each node's longest axis (vectorised
    over all nodes of a level); → [n_leaves, size] indices, −1 for padding."""
    n = len(points)
    levels = max(0, math.ceil(math.log2(max(n / size, 1.0))))
    total = size * 2**levels
    nodes = np.concatenate([np.arange(n), np.full(total - n, -1)]).reshape(1, total)
    for _ in range(levels):
        valid = nodes >= 0
        c = points[np.maximum(nodes, 0)]
        hi = np.where(valid[..., None], c, -np.inf).max(1)
        lo = np.where(valid[..., None], c, np.inf).min(1)
        with np.errstate(invalid="ignore"):
            axis = np.nan_to_num(hi - lo, nan=0.0, posinf=0.0, neginf=0.0).argmax(1)
        key = np.take_along_axis(c, axis[:, None, None], 2)[..., 0]
        key = np.where(valid, key, np.inf)
        order = np.argsort(key, axis=1, kind="stable")
        nodes = np.take_along_axis(nodes, order, 1).reshape(-1, nodes.shape[1] // 2)
    return nodes[(nodes >= 0).any(1)]


def _cluster_triangles(tris: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Group triangles [F,3,3] into compact clusters [K,size,3,3] (+ validity mask): first by size class (powers of
    two of the centroid-to-vertex radius), so a few long slivers cannot inflate the bounding spheres of many
    small-triangle clusters, then by kd-tree median splits of the centroids (consecutive clusters stay close, so
    runs of them form the second level)."""
    centroid = tris.mean(1)
    rho = np.linalg.norm(tris - centroid[:, None], axis=-1).max(1)
    ref = max(float(np.median(rho)), 1e-12)
    size_class = np.clip(np.floor(np.log2(np.maximum(rho, 1e-30) / ref)), 0, 30).astype(np.int64)
    leaves = []
    for c in np.unique(size_class):
        idx = np.where(size_class == c)[0]
        leaf = _kd_leaves(centroid[idx], size)
        leaves.append(np.where(leaf >= 0, idx[np.maximum(leaf, 0)], -1))
    leaf = np.concatenate(leaves)
    mask = leaf >= 0
    filler = leaf[np.arange(len(leaf)), mask.argmax(1)]  # a valid triangle of the same leaf
    leaf = np.where(mask, leaf, filler[:, None])
    return tris[leaf], mask


MAX_PARITY_PARTS = 64  # closed parts whose boxes overlap: past this many, winding numbers throughout


def overlapping_parts(mesh: trimesh.Trimesh) -> np.ndarray:
    """Bounding boxes [P, 2, 3] (min, max) of the mesh's connected parts whose box overlaps another part's."""
    labels = part_labels(mesh)
    if labels.max(initial=0) == 0:
        return np.zeros((0, 2, 3))
    tris = np.asarray(mesh.triangles)
    lo = np.full((labels.max() + 1, 3), np.inf)
    hi = np.full((labels.max() + 1, 3), -np.inf)
    np.minimum.at(lo, labels, tris.min(1))
    np.maximum.at(hi, labels, tris.max(1))
    meet = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=-1)
    np.fill_diagonal(meet, False)
    keep = meet.any(1)
    return np.stack([lo[keep], hi[keep]], 1)


def in_two_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Whether each point [N, 3] lies inside at least two of ``boxes`` [P, 2, 3] → bool [N]."""
    count = np.zeros(len(points), dtype=np.int64)
    for lo, hi in boxes:
        count += np.all((points >= lo) & (points <= hi), axis=1)
    return count >= 2


class MeshSDF:
    """Signed distances, winding numbers and inside tests against one mesh; build once, query many times.

    ``inside``: "auto" (default) uses Embree ray parity when the mesh is watertight and consistently wound (exact
    there, far cheaper; the winding number decides for points inside the boxes of two overlapping closed parts,
    which parity counts as outside, and throughout past ``MAX_PARITY_PARTS`` such parts) and the fast winding number
    otherwise; "winding" always uses winding numbers;
    "ray" forces ray parity. ``exact=True`` sums every triangle exactly (slow; for tests and references).
    Clusters hold ``cluster_size`` triangles, groups ``group_size`` clusters; one farther than ``beta`` × its radius
    contributes its dipole term.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, cluster_size: int = 8, group_size: int = 8,
                 beta: float = 2.5, repair: bool = True, exact: bool = False, inside: str = "auto",
                 chunk: int = 1024) -> None:
        if inside not in ("auto", "winding", "ray"):
            raise ValueError("inside must be 'auto', 'winding' or 'ray'")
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
        self._max_edge = float(mesh.edges_unique_length.max())
        tris = np.asarray(mesh.triangles, dtype=np.float64)  # [F, 3, 3]
        n_faces = len(tris)
        s = n_faces if exact else max(1, min(int(cluster_size), n_faces))
        tris, mask = _cluster_triangles(tris, s)
        k = len(tris)
        cross = np.cross(tris[:, :, 1] - tris[:, :, 0], tris[:, :, 2] - tris[:, :, 0]) * 0.5 * mask[..., None]
        area = np.linalg.norm(cross, axis=-1)
        centroid = tris.mean(2)
        w = np.where(area.sum(1, keepdims=True) > 0, area, mask.astype(float))
        center = (centroid * w[..., None]).sum(1) / np.maximum(w.sum(1), 1e-30)[:, None]
        radius = np.linalg.norm(tris - center[:, None, None, :], axis=-1).reshape(k, -1).max(1)
        normal_sum = cross.sum(1)
        # second level: consecutive clusters (Morton order) grouped in ``group_size``
        g = 1 if exact else max(1, int(group_size))
        n_groups = math.ceil(k / g)
        gid = np.arange(k) // g
        c_area = np.maximum(area.sum(1), 1e-30)
        g_center = np.stack([np.bincount(gid, c_area * center[:, i], n_groups) for i in range(3)], 1)
        g_center /= np.bincount(gid, c_area, n_groups)[:, None]
        g_radius = np.zeros(n_groups)
        np.maximum.at(g_radius, gid, np.linalg.norm(center - g_center[gid], axis=1) + radius)
        g_normal = np.stack([np.bincount(gid, normal_sum[:, i], n_groups) for i in range(3)], 1)
        self._g = g
        self._cluster_size = tris.shape[1]
        # component-major copy [9, K, S] (a.xyz, b.xyz, c.xyz): gathers give contiguous per-component slices
        ta, tab, tac = tris[:, :, 0], tris[:, :, 1] - tris[:, :, 0], tris[:, :, 2] - tris[:, :, 0]
        comps = [ta[..., i] for i in range(3)] + [tab[..., i] for i in range(3)] + [tac[..., i] for i in range(3)]
        comps += [(tab * tab).sum(-1), (tab * tac).sum(-1), (tac * tac).sum(-1)]
        self._tc = torch.from_numpy(np.ascontiguousarray(np.stack(comps)))  # [12, K, S]
        self._mask = torch.from_numpy(mask)
        self._center = torch.from_numpy(center)
        self._radius = torch.from_numpy(radius)
        self._normal_sum = torch.from_numpy(normal_sum)
        self._g_center = torch.from_numpy(g_center)
        self._g_radius = torch.from_numpy(g_radius)
        self._g_normal = torch.from_numpy(g_normal)
        self._c3 = self._center.T.contiguous()
        use_ray = inside == "ray" or (inside == "auto" and not exact and watertight)  # parity ignores orientation
        # parity counts a point inside two overlapping closed parts as outside: there the winding number decides
        self._parts = overlapping_parts(mesh) if use_ray and inside == "auto" else np.zeros((0, 2, 3))
        if len(self._parts) > MAX_PARITY_PARTS:
            use_ray, self._parts = False, np.zeros((0, 2, 3))
        winding = "winding_number" if exact or k == 1 else "fast_winding_number"
        method = "ray_parity" if use_ray else winding
        self._use_ray = use_ray
        self.report = SDFReport(method=method, watertight=watertight, winding_consistent=consistent,
                                repairs=tuple(repairs), n_faces=n_faces)

    STATE = ("_tc", "_mask", "_center", "_radius", "_normal_sum", "_g_center", "_g_radius", "_g_normal")
    VERSION = 2  # of the build: part of stored structures' keys

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The structure as named arrays (for :class:`~service.core.cache.DiskCache`); :meth:`from_arrays` inverts
        it."""
        r = self.report
        return {**{name: getattr(self, name).numpy() for name in self.STATE},
                "vertices": np.asarray(self.mesh.vertices), "faces": np.asarray(self.mesh.faces),
                "scalars": np.array([self.beta, self.chunk, self._g, self._cluster_size, self._max_edge,
                                     self._use_ray, r.watertight, r.winding_consistent, r.n_faces], dtype=np.float64),
                "method": np.array(r.method), "repairs": np.array(",".join(r.repairs)), "parts": self._parts}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> MeshSDF:
        sdf = cls.__new__(cls)
        sdf.mesh = trimesh.Trimesh(arrays["vertices"], arrays["faces"], process=False)
        beta, chunk, g, size, max_edge, use_ray, watertight, consistent, n_faces = arrays["scalars"].tolist()
        sdf.beta, sdf.chunk, sdf._g, sdf._cluster_size, sdf._max_edge = beta, int(chunk), int(g), int(size), max_edge
        sdf._use_ray = bool(use_ray)
        sdf._parts = np.asarray(arrays["parts"], dtype=np.float64).reshape(-1, 2, 3)
        sdf._vertex_tree = cKDTree(sdf.mesh.vertices)
        for name in cls.STATE:
            setattr(sdf, name, torch.from_numpy(np.ascontiguousarray(arrays[name])))
        sdf._c3 = sdf._center.T.contiguous()
        repairs = tuple(r for r in str(arrays["repairs"]).split(",") if r)
        sdf.report = SDFReport(method=str(arrays["method"]), watertight=bool(watertight),
                               winding_consistent=bool(consistent), repairs=repairs, n_faces=int(n_faces))
        return sdf

    def nbytes(self) -> int:
        """Resident bytes of the structure: its tensors, the mesh's arrays and what trimesh cached on it."""
        tensors = sum(t.numel() * t.element_size() for t in vars(self).values() if isinstance(t, torch.Tensor))
        cached = sum(v.nbytes for v in self.mesh._cache.cache.values() if isinstance(v, np.ndarray))
        mesh = np.asarray(self.mesh.vertices).nbytes + np.asarray(self.mesh.faces).nbytes
        return tensors + cached + mesh + self._vertex_tree.data.nbytes * 3

    def drop_mesh_cache(self) -> None:
        """Forget what trimesh cached on the repaired mesh while it was checked and repaired (edges, adjacency,
        ...; about 14 MiB for 50k faces): queries recompute what they need from the vertices and faces. (Not for a
        mesh whose users read cached normals of a repair: an inversion negates cached normals, which then differ in
        the last bit from recomputed ones.)"""
        self.mesh._cache.clear()

    # -- internals ------------------------------------------------------------------------------------------------

    def _pair_step(self) -> int:
        # (point, cluster) pairs per batch, so one batch touches about 2^17 triangles
        return max(1, (1 << 17) // self._cluster_size)

    def _cluster_distance(self, p: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        # exact distance of points p [m, 3] to the nearest triangle of clusters k [m]
        out = torch.empty(len(k), dtype=torch.float64)
        step = self._pair_step()
        for s in range(0, len(k), step):
            q = p[s:s + step]
            d = point_triangle_distance((q[:, 0:1], q[:, 1:2], q[:, 2:3]), self._gather(k[s:s + step]))
            out[s:s + step] = torch.where(self._mask[k[s:s + step]], d, torch.full_like(d, math.inf)).amin(1)
        return out

    def _gather(self, k: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self._tc.index_select(1, k).unbind(0))  # 12 x [m, S]

    def _expand(self, qi: torch.Tensor, gi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # (point, group) pairs → (point, cluster) pairs for the clusters of each group
        ki = (gi[:, None] * self._g + torch.arange(self._g)[None]).reshape(-1)
        qi = qi[:, None].expand(-1, self._g).reshape(-1)
        keep = ki < len(self._center)
        return qi[keep], ki[keep]

    # -- queries ------------------------------------------------------------------------------------------------

    def winding_number(self, points: np.ndarray) -> np.ndarray:
        """Generalised winding number of each point [N, 3] → [N] (≈1 inside, ≈0 outside), in compiled code."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        out = np.empty(len(p))
        arrays = (self._g_center.numpy(), self._g_radius.numpy(), self._g_normal.numpy(), self._center.numpy(),
                  self._radius.numpy(), self._normal_sum.numpy(), self._tc.numpy(), self._mask.numpy(), self._g,
                  self.beta)

        def chunk(lo: int, hi: int) -> None:
            out[lo:hi] = _winding_numbers(p[lo:hi], *arrays)

        run_chunks(chunk, len(p), min_chunk=64)
        return out

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Inside test → bool [N]: ray parity for watertight meshes, winding number > 0.5 otherwise (see report)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self._use_ray:
            return self._ray_parity(pts)
        return self.winding_number(pts) > 0.5

    def _ray_parity(self, pts: np.ndarray) -> np.ndarray:
        """Ray parity along one fixed direction, forwards and backwards. Where the two disagree (a ray through an
        edge or a vertex counts one crossing twice, or none) and neither leaves the mesh without a hit, the winding
        number decides. (trimesh's ``contains_points`` casts those again in a direction drawn from numpy's global
        random state, so one point could come out inside on one call and outside on the next.)"""
        out = np.zeros(len(pts), dtype=bool)
        lo, hi = self.mesh.bounds
        box = np.all((pts >= lo) & (pts <= hi), axis=1)
        if not box.any():
            return out
        q = pts[box]
        d = np.broadcast_to(RAY_DIRECTION, q.shape)
        _, ray, _ = self.mesh.ray.intersects_location(np.vstack((q, q)), np.vstack((d, -d)), multiple_hits=True)
        hits = np.bincount(ray, minlength=2 * len(q)).reshape(2, -1)
        odd = hits % 2 == 1
        agree = odd[0] == odd[1]
        inside = agree & odd[0]
        broken = ~agree & (hits > 0).all(0)  # (a ray that leaves without a hit: outside)
        if len(self._parts):
            broken |= in_two_boxes(q, self._parts)
        if broken.any():
            inside[broken] = self.winding_number(q[broken]) > 0.5
        out[box] = inside
        return out

    def unsigned_distance(self, points: np.ndarray, max_distance: float | None = None) -> np.ndarray:
        """Exact distance of each point [N, 3] to the nearest point of the surface → [N].

        With ``max_distance``, distances beyond it come back as ``max_distance`` (never more than the true value),
        which skips nearly all work for far points — use it when only near-surface values matter (contact,
        penetration thresholds of a body against a large receptacle).
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        ub_np, _ = self._vertex_tree.query(pts, k=1)  # a vertex is on the surface: an upper bound
        p_all = torch.as_tensor(pts)
        ub_all = torch.as_tensor(ub_np) * (1 + 1e-9) + 1e-12
        if max_distance is not None:
            ub_all = ub_all.clamp_max(float(max_distance))
            # every surface point lies within the longest edge of a vertex: farther points cannot be nearer than cap
            active = np.nonzero(ub_np - self._max_edge <= float(max_distance))[0]
            out = ub_all.clone()
            if len(active) and len(active) < len(pts):
                out[torch.as_tensor(active)] = torch.as_tensor(self.unsigned_distance(pts[active], max_distance))
                return out.numpy()
            if not len(active):
                return out.numpy()
        out = torch.empty(len(p_all), dtype=torch.float64)
        for start in range(0, len(p_all), self.chunk):
            p = p_all[start:start + self.chunk]
            best = ub_all[start:start + self.chunk].clone()
            dist = torch.cdist(p, self._g_center, compute_mode="donot_use_mm_for_euclid_dist")
            qi, ki = self._expand(*torch.nonzero(dist - self._g_radius[None] <= best[:, None], as_tuple=True))
            cx, cy, cz = self._c3[0, ki] - p[qi, 0], self._c3[1, ki] - p[qi, 1], self._c3[2, ki] - p[qi, 2]
            lower = torch.sqrt(cx * cx + cy * cy + cz * cz) - self._radius[ki]
            keep = lower <= best[qi]
            qi, ki, lower = qi[keep], ki[keep], lower[keep]
            # visit clusters nearest-first per point: the first exact distances tighten the bound for the rest
            first = torch.full((len(p),), math.inf, dtype=torch.float64).scatter_reduce(0, qi, lower, reduce="amin")
            is_first = lower <= first[qi]
            best.scatter_reduce_(0, qi[is_first], self._cluster_distance(p[qi[is_first]], ki[is_first]),
                                 reduce="amin")
            rest = ~is_first & (lower <= best[qi])
            if rest.any():
                best.scatter_reduce_(0, qi[rest], self._cluster_distance(p[qi[rest]], ki[rest]), reduce="amin")
            out[start:start + len(p)] = best
        return out.numpy()

    def signed_distance(self, points: np.ndarray, max_distance: float | None = None) -> np.ndarray:
        """Signed distance [N]: negative inside, positive outside (inside test as in :meth:`contains`); magnitudes
        capped at ``max_distance`` when given (see :meth:`unsigned_distance`)."""
        d = self.unsigned_distance(points, max_distance)
        return np.where(self.contains(points), -d, d)


def boundary_sides(sdf: MeshSDF, points: np.ndarray, normals: np.ndarray, offset: float = 3e-4
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Surface samples as the inside test sees the solid → (outward normals [S, 3], on the boundary [S] bool).

    A face may not bound the solid the inside test defines: one buried where parts overlap, or one inside a pocket
    that the winding number fills, has the solid on both sides (off the boundary); one wound the wrong way has it in
    front (its normal turned). A sheet with the solid on neither side keeps its normal. ``offset``: how far either
    side of a sample the test looks (m)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    front = sdf.contains(p + offset * n)
    on = np.ones(len(p), dtype=bool)
    turned = np.zeros(len(p), dtype=bool)
    if front.any():
        back = sdf.contains(p[front] - offset * n[front])
        on[front] = ~back
        turned[front] = ~back
    return np.where(turned[:, None], -n, n), on


def signed_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    **kwargs: Any) -> tuple[np.ndarray, SDFReport]:
    """One-shot signed distance of ``points`` to the mesh (negative inside) and the report of how it was computed."""
    sdf = MeshSDF(vertices, faces, **kwargs)
    return sdf.signed_distance(points), sdf.report
