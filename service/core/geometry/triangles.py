"""Closest points on triangles (Ericson, *Real-Time Collision Detection* §5.1.5), in torch, batched and broadcast:
the one routine behind the metrics' exact distances, the contact stage's exact object surface and the grasp
synthesiser's contact normals.

Triangles are passed as their *region constants* — a (x, y, z), ab, ac, |ab|², ab·ac, |ac|² as twelve component
tensors — so that only two dot products per (point, triangle) pair depend on the point; points as (x, y, z)
component tensors that broadcast against them. :func:`triangle_offset` is the same routine compiled (numba), one
point and one triangle at a time, the same operations in the same order, for the loops that query a few candidate
triangles per point (the grid build, the contact stage's object surface).
"""

from __future__ import annotations

import numba
import numpy as np
import torch

Vec = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
_EPS = 1e-20


def dot(u: tuple[torch.Tensor, ...], v: tuple[torch.Tensor, ...]) -> torch.Tensor:
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def sub(u: tuple[torch.Tensor, ...], v: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    return u[0] - v[0], u[1] - v[1], u[2] - v[2]


def region_constants(triangles: torch.Tensor) -> torch.Tensor:
    """Triangles [..., 3, 3] (corners a, b, c) → their constants [12, ...]: a.xyz, ab.xyz, ac.xyz, |ab|², ab·ac,
    |ac|² (index the last dimensions, then ``unbind(0)`` for the routine's argument)."""
    a = triangles[..., 0, :]
    ab, ac = triangles[..., 1, :] - a, triangles[..., 2, :] - a
    comps = [a[..., i] for i in range(3)] + [ab[..., i] for i in range(3)] + [ac[..., i] for i in range(3)]
    comps += [(ab * ab).sum(-1), (ab * ac).sum(-1), (ac * ac).sum(-1)]
    return torch.stack(comps)


def closest_offsets(p: Vec, tri: tuple[torch.Tensor, ...]
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """The offset p − c from each triangle's point c nearest to p, as (x, y, z) components, and (s, t) with
    c = a + s·ab + t·ac, picked region by region (Ericson's tests, the later ones overriding the earlier, as the
    reference's if-chain returns first). Only d1 = ab·ap and d2 = ac·ap depend on p; the other four products follow from
    the constants."""
    a_, ab, ac = tri[0:3], tri[3:6], tri[6:9]
    abab, abac, acac = tri[9], tri[10], tri[11]
    ap = sub(p, a_)
    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = d1 - abab, d2 - abac
    d5, d6 = d1 - abac, d2 - acac
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def safe(x: torch.Tensor) -> torch.Tensor:
        return torch.where(x.abs() < _EPS, torch.full_like(x, _EPS), x)

    denom = safe(va + vb + vc)
    s, t = vb / denom, vc / denom  # inside the face
    zero, one = torch.zeros_like(s), torch.ones_like(s)
    w = (d4 - d3) / safe((d4 - d3) + (d5 - d6))
    m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)  # edge BC
    s, t = torch.where(m, 1 - w, s), torch.where(m, w, t)
    w = d2 / safe(d2 - d6)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)  # edge AC
    s, t = torch.where(m, zero, s), torch.where(m, w, t)
    m = (d6 >= 0) & (d5 <= d6)  # vertex C
    s, t = torch.where(m, zero, s), torch.where(m, one, t)
    w = d1 / safe(d1 - d3)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)  # edge AB
    s, t = torch.where(m, w, s), torch.where(m, zero, t)
    m = (d3 >= 0) & (d4 <= d3)  # vertex B
    s, t = torch.where(m, one, s), torch.where(m, zero, t)
    m = (d1 <= 0) & (d2 <= 0)  # vertex A
    s, t = torch.where(m, zero, s), torch.where(m, zero, t)
    return ap[0] - s * ab[0] - t * ac[0], ap[1] - s * ab[1] - t * ac[1], ap[2] - s * ab[2] - t * ac[2], (s, t)


def point_triangle_distance(p: Vec, tri: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """Exact distance from points p to triangles (component tensors, see :func:`closest_offsets`)."""
    dx, dy, dz, _ = closest_offsets(p, tri)
    return torch.sqrt(dx * dx + dy * dy + dz * dz)


def closest_points(points: torch.Tensor, triangles: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Points [..., 3] and triangles [..., 3, 3] (broadcast) → the nearest points on the triangles [..., 3] and
    their barycentric coordinates [..., 3] (weights of a, b, c)."""
    tri = region_constants(triangles).unbind(0)
    dx, dy, dz, (s, t) = closest_offsets((points[..., 0], points[..., 1], points[..., 2]), tri)
    nearest = points - torch.stack([dx, dy, dz], -1)
    return nearest, torch.stack([1 - s - t, s, t], -1)


def distance_to_triangles(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Exact distance from each point [N, 3] to its own triangle [N, 3, 3] (row by row) → [N]."""
    p = torch.as_tensor(np.asarray(points, dtype=np.float64))
    tri = region_constants(torch.as_tensor(np.asarray(triangles, dtype=np.float64))).unbind(0)
    return point_triangle_distance((p[:, 0], p[:, 1], p[:, 2]), tri).numpy()


@numba.njit(cache=True)
def _safe(x: float) -> float:
    return _EPS if abs(x) < _EPS else x


@numba.njit(cache=True)
def triangle_offset(px: float, py: float, pz: float, tris: np.ndarray, f: int) -> tuple[float, float, float]:
    """p − c for triangle ``f`` of tris [F, 3, 3] (corners a, b, c), c its point nearest to p: the operations of
    :func:`closest_offsets` in its order, region by region (the later tests overriding the earlier)."""
    ax, ay, az = tris[f, 0, 0], tris[f, 0, 1], tris[f, 0, 2]
    abx, aby, abz = tris[f, 1, 0] - ax, tris[f, 1, 1] - ay, tris[f, 1, 2] - az
    acx, acy, acz = tris[f, 2, 0] - ax, tris[f, 2, 1] - ay, tris[f, 2, 2] - az
    abab = abx * abx + aby * aby + abz * abz
    abac = abx * acx + aby * acy + abz * acz
    acac = acx * acx + acy * acy + acz * acz
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    d3, d4 = d1 - abab, d2 - abac
    d5, d6 = d1 - abac, d2 - acac
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = _safe(va + vb + vc)
    s, t = vb / denom, vc / denom
    if va <= 0 and d4 - d3 >= 0 and d5 - d6 >= 0:  # edge BC
        w = (d4 - d3) / _safe((d4 - d3) + (d5 - d6))
        s, t = 1 - w, w
    if vb <= 0 and d2 >= 0 and d6 <= 0:  # edge AC
        s, t = 0.0, d2 / _safe(d2 - d6)
    if d6 >= 0 and d5 <= d6:  # vertex C
        s, t = 0.0, 1.0
    if vc <= 0 and d1 >= 0 and d3 <= 0:  # edge AB
        s, t = d1 / _safe(d1 - d3), 0.0
    if d3 >= 0 and d4 <= d3:  # vertex B
        s, t = 1.0, 0.0
    if d1 <= 0 and d2 <= 0:  # vertex A
        s, t = 0.0, 0.0
    return apx - s * abx - t * acx, apy - s * aby - t * acy, apz - s * abz - t * acz


@numba.njit(cache=True)
def nearest_of_triangles(points: np.ndarray, faces: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Exact distance [M] from each point [M, 3] to the nearest of its candidate triangles faces [M, k] (indices
    into tris [F, 3, 3])."""
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        best = np.inf
        for j in range(faces.shape[1]):
            dx, dy, dz = triangle_offset(points[i, 0], points[i, 1], points[i, 2], tris, faces[i, j])
            best = min(best, dx * dx + dy * dy + dz * dz)
        out[i] = np.sqrt(best)
    return out
