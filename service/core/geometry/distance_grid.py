"""The voxel build of a mesh's signed-distance grid, in compiled code (numba): the steps of
:mod:`service.core.geometry.distance_field` without the arrays of every surface sample and every node's triangle.

1. **votes**: every deterministic surface sample (see :func:`sample_plan`) votes for its nearest grid node; per node
   the sample nearest to it is kept (ties: the first sample in the samples' order);
2. **nearest occupied node** of every node: the exact Euclidean feature transform of the voted nodes
   (:func:`feature_transform`: scipy's algorithm and answers, on every core);
3. slab by slab (x = const, on every core) the exact distance of each node to the kept sample's triangle, whether the
   node lies behind that triangle and whether the triangle bounds a solid, and the clamped value; then the surface
   shell's enclosed interior (a flood fill: ``binary_fill_holes``' answer) and the signs. About 26 bytes a node at the
   peak (the feature transform's indices are half of it), where the arrays took several hundred.

Every float operation is the one the array formulation did, in the same order (sums left to right; the outward
test's dot product as ``numpy.einsum`` sums three products here: x, z, then y), so the values are the same bit for
bit; ``tests/unit/geometry/test_distance_grid.py`` holds the array formulation as the oracle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch
import trimesh

from service.core.geometry.triangles import triangle_offset
from service.core.parallel import run_chunks


@dataclass(frozen=True)
class SamplePlan:
    """The order of a mesh's surface samples at some spacing: lattice samples face by face, faces grouped by their
    (``n1``, ``n2``) edge step counts in sorted order, then the samples inside edge b→c, grouped by ``n3``."""

    n1: np.ndarray  # [F] steps along edge a→b
    n2: np.ndarray  # [F] steps along edge a→c
    n3: np.ndarray  # [F] steps along edge b→c
    lattice_faces: np.ndarray  # faces in the lattice samples' order
    edge_faces: np.ndarray  # faces in the edge samples' order (only those with n3 ≥ 2)


def sample_plan(triangles: np.ndarray, spacing: float) -> SamplePlan:
    """As many lattice steps along each edge as it needs for samples at most about ``spacing`` apart."""
    ab, ac, bc = (triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0],
                  triangles[:, 2] - triangles[:, 1])
    n1 = np.maximum(np.ceil(np.linalg.norm(ab, axis=1) / spacing).astype(np.int64), 1)
    n2 = np.maximum(np.ceil(np.linalg.norm(ac, axis=1) / spacing).astype(np.int64), 1)
    n3 = np.maximum(np.ceil(np.linalg.norm(bc, axis=1) / spacing).astype(np.int64), 1)
    faces = np.arange(len(triangles))
    lattice = np.lexsort((faces, n2, n1))
    edges = np.lexsort((faces, n3))
    return SamplePlan(n1, n2, n3, lattice, edges[n3[edges] >= 2])


@numba.njit(cache=True)
def _lattice_keep(i: int, j: int, a: int, b: int) -> bool:
    return (i / a + j / b) <= 1.0 + 1e-9


@numba.njit(cache=True)
def _vote(tris, n1, n2, n3, lattice_faces, edge_faces, lo, res, shape, best_d2, best_face, best_code):
    """Per node the nearest sample (first in order on ties): its face and code (lattice i·(n2+1)+j, or −k for the
    k-th point inside edge b→c). Returns the number of samples."""
    sx, sy, sz = shape[0], shape[1], shape[2]
    count = 0
    for pass_ in range(2):
        faces = lattice_faces if pass_ == 0 else edge_faces
        for q in range(len(faces)):
            f = faces[q]
            ax, ay, az = tris[f, 0, 0], tris[f, 0, 1], tris[f, 0, 2]
            if pass_ == 0:
                a, b = n1[f], n2[f]
                abx, aby, abz = tris[f, 1, 0] - ax, tris[f, 1, 1] - ay, tris[f, 1, 2] - az
                acx, acy, acz = tris[f, 2, 0] - ax, tris[f, 2, 1] - ay, tris[f, 2, 2] - az
                ni, nj = a + 1, b + 1
            else:
                c = n3[f]
                bx, by, bz = tris[f, 1, 0], tris[f, 1, 1], tris[f, 1, 2]
                bcx, bcy, bcz = tris[f, 2, 0] - bx, tris[f, 2, 1] - by, tris[f, 2, 2] - bz
                ni, nj = c - 1, 1
            for i in range(ni):
                for j in range(nj):
                    if pass_ == 0:
                        if not _lattice_keep(i, j, a, b):
                            continue
                        u, v = i / a, j / b
                        px, py, pz = ax + u * abx + v * acx, ay + u * aby + v * acy, az + u * abz + v * acz
                        code = i * (b + 1) + j
                    else:
                        w = (i + 1) / c
                        px, py, pz = bx + w * bcx, by + w * bcy, bz + w * bcz
                        code = -(i + 1)
                    count += 1
                    cx = min(max(np.int64(np.rint((px - lo[0]) / res)), 0), sx - 1)
                    cy = min(max(np.int64(np.rint((py - lo[1]) / res)), 0), sy - 1)
                    cz = min(max(np.int64(np.rint((pz - lo[2]) / res)), 0), sz - 1)
                    dx = px - (lo[0] + cx * res)
                    dy = py - (lo[1] + cy * res)
                    dz = pz - (lo[2] + cz * res)
                    d2 = dx * dx + dy * dy + dz * dz
                    node = (cx * sy + cy) * sz + cz
                    if d2 < best_d2[node]:
                        best_d2[node] = d2
                        best_face[node] = f
                        best_code[node] = code
    return count


@numba.njit(cache=True, nogil=True)
def _feature_lines(feat, axis, b0, b1):
    """One pass of the exact Euclidean feature transform (Maurer et al. 2003) along ``axis``, on the lines whose
    first other coordinate is in ``b0..b1−1``: each node takes the nearest of the features its line's nodes hold
    (the lower envelope of their parabolas; a feature that no node of the line has nearest is removed as Maurer's
    test says, and ties keep the earlier one). ``feat`` [3, X, Y, Z] int32 holds each node's feature (−1: none)."""
    shape = feat.shape[1:]
    n = shape[axis]
    ob = 1 if axis == 0 else 0
    oc = 1 if axis == 2 else 2
    kept = np.empty((n, 3), np.int64)
    node = np.empty(3, np.int64)
    for ib in range(b0, b1):
        for ic in range(shape[oc]):
            node[ob], node[oc] = ib, ic
            last = -1
            for ii in range(n):
                node[axis] = ii
                x, y, z = node[0], node[1], node[2]
                if feat[0, x, y, z] < 0:
                    continue
                fx, fy, fz = feat[0, x, y, z], feat[1, x, y, z], feat[2, x, y, z]
                w_r = 0.0  # squared distance of the new feature from the line
                for jj in range(3):
                    if jj != axis:
                        t = (fx if jj == 0 else fy if jj == 1 else fz) - node[jj]
                        w_r += t * t
                while last >= 1:
                    a = kept[last, axis] - kept[last - 1, axis]
                    b = ii - kept[last, axis]
                    c = a + b
                    u_r = 0.0
                    v_r = 0.0
                    for jj in range(3):
                        if jj != axis:
                            tu = kept[last - 1, jj] - node[jj]
                            tv = kept[last, jj] - node[jj]
                            u_r += tu * tu
                            v_r += tv * tv
                    if c * v_r - b * u_r - a * w_r - a * b * c <= 0.0:
                        break
                    last -= 1
                last += 1
                kept[last, 0], kept[last, 1], kept[last, 2] = fx, fy, fz
            if last == -1:
                continue
            top, last = last, 0
            for ii in range(n):
                node[axis] = ii
                d1 = 0.0
                for jj in range(3):
                    t = kept[last, jj] - node[jj]
                    d1 += t * t
                while last < top:
                    d2 = 0.0
                    for jj in range(3):
                        t = kept[last + 1, jj] - node[jj]
                        d2 += t * t
                    if d1 <= d2:
                        break
                    d1 = d2
                    last += 1
                x, y, z = node[0], node[1], node[2]
                feat[0, x, y, z], feat[1, x, y, z], feat[2, x, y, z] = kept[last, 0], kept[last, 1], kept[last, 2]


@numba.njit(cache=True)
def _own_features(occupied, feat):
    """Occupied nodes are their own features; the others have none yet."""
    sx, sy, sz = occupied.shape
    for i in range(sx):
        for j in range(sy):
            for k in range(sz):
                if occupied[i, j, k]:
                    feat[0, i, j, k], feat[1, i, j, k], feat[2, i, j, k] = i, j, k
                else:
                    feat[0, i, j, k] = feat[1, i, j, k] = feat[2, i, j, k] = -1


def feature_transform(occupied: np.ndarray) -> np.ndarray:
    """The nearest occupied node of every node of a 3-D grid: indices [3, X, Y, Z] int32, the same as
    ``scipy.ndimage.distance_transform_edt(~occupied, return_distances=False, return_indices=True)`` (its
    algorithm, ties included), with each pass's lines on every core."""
    occupied = np.ascontiguousarray(occupied, dtype=np.bool_)
    feat = np.empty((3, *occupied.shape), dtype=np.int32)
    _own_features(occupied, feat)
    for axis in range(3):
        run_chunks(lambda lo, hi, axis=axis: _feature_lines(feat, axis, lo, hi), occupied.shape[1 if axis == 0 else 0])
    return feat


@numba.njit(cache=True)
def _sample_point(tris, n1, n2, n3, f, code):
    """The position of sample ``code`` of face ``f`` (see :func:`_vote`)."""
    if code >= 0:
        b = n2[f]
        i, j = code // (b + 1), code % (b + 1)
        u, v = i / n1[f], j / b
        ax, ay, az = tris[f, 0, 0], tris[f, 0, 1], tris[f, 0, 2]
        abx, aby, abz = tris[f, 1, 0] - ax, tris[f, 1, 1] - ay, tris[f, 1, 2] - az
        acx, acy, acz = tris[f, 2, 0] - ax, tris[f, 2, 1] - ay, tris[f, 2, 2] - az
        return ax + u * abx + v * acx, ay + u * aby + v * acy, az + u * abz + v * acz
    w = -code / n3[f]
    bx, by, bz = tris[f, 1, 0], tris[f, 1, 1], tris[f, 1, 2]
    return (bx + w * (tris[f, 2, 0] - bx), by + w * (tris[f, 2, 1] - by), bz + w * (tris[f, 2, 2] - bz))


@numba.njit(cache=True)
def triangle_distance_squared(px: float, py: float, pz: float, tris: np.ndarray, f: int) -> float:
    """Squared exact distance of a point to triangle ``f`` (:func:`~service.core.geometry.triangles.triangle_offset`;
    the square root is left to torch, whose float64 ``sqrt`` is not always the correctly rounded one the compiled
    code would take)."""
    dx, dy, dz = triangle_offset(px, py, pz, tris, f)
    return dx * dx + dy * dy + dz * dz


BEHIND, SOLID, SURFACE = 1, 2, 4  # node flags
SLAB_NODES = 1 << 19  # nodes per square-root call


@numba.njit(cache=True, nogil=True)
def _slabs_squared(i0, i1, feature, best_face, best_code, tris, n1, n2, n3, normals, solid_faces, lo, res, d2,
                   flags_zyx):
    """Nodes ``(i0..i1−1, ·, ·)``: squared distance to the kept sample's triangle of the nearest occupied node (into
    ``d2``, [((i − i0)·ny + j)·nz + k]), and the flags BEHIND (the node is behind that triangle) and SOLID (the
    triangle bounds a solid)."""
    sy, sz = feature.shape[2], feature.shape[3]
    for i in range(i0, i1):
        x = lo[0] + res * i
        for j in range(sy):
            y = lo[1] + res * j
            for k in range(sz):
                z = lo[2] + res * k
                o = (feature[0, i, j, k] * sy + feature[1, i, j, k]) * sz + feature[2, i, j, k]
                f = best_face[o]
                d2[((i - i0) * sy + j) * sz + k] = triangle_distance_squared(x, y, z, tris, f)
                qx, qy, qz = _sample_point(tris, n1, n2, n3, f, best_code[o])
                px, pz, py = (x - qx) * normals[f, 0], (z - qz) * normals[f, 2], (y - qy) * normals[f, 1]
                flag = BEHIND if (px + pz) + py < 0 else 0
                if solid_faces[f]:
                    flag += SOLID
                flags_zyx[k, j, i] = flag


@numba.njit(cache=True)
def _slabs_values(i0, i1, dist, flags_zyx, res, band, shell, out_zyx):
    """Nodes ``(i0..i1−1, ·, ·)`` from their distances: the SURFACE flag (within ``res``) and the clamped value, its
    sign left positive where the node's triangle bounds a solid (decided once the enclosed nodes are known)."""
    sz, sy = out_zyx.shape[0], out_zyx.shape[1]
    for i in range(i0, i1):
        for j in range(sy):
            for k in range(sz):
                d = dist[((i - i0) * sy + j) * sz + k]
                flag = flags_zyx[k, j, i]
                if d <= res:
                    flag += SURFACE
                    flags_zyx[k, j, i] = flag
                v = min(d, band) if flag & SOLID else min(max(d - shell, -band), band)
                out_zyx[k, j, i] = np.float32(v)


@numba.njit(cache=True)
def _enclosed(flags_zyx):
    """The nodes no 6-connected path of non-surface nodes joins to the grid's border: the surface shell and what it
    encloses (``scipy.ndimage.binary_fill_holes`` of the SURFACE flags, as a flood fill from the border)."""
    nz, ny, nx = flags_zyx.shape
    reached = np.zeros((nz, ny, nx), dtype=np.bool_)
    stack = np.empty(nz * ny * nx, dtype=np.int64)
    top = 0
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                border = k == 0 or k == nz - 1 or j == 0 or j == ny - 1 or i == 0 or i == nx - 1
                if border and not flags_zyx[k, j, i] & SURFACE:
                    reached[k, j, i] = True
                    stack[top] = (k * ny + j) * nx + i
                    top += 1
    while top > 0:
        top -= 1
        node = stack[top]
        k, rest = node // (ny * nx), node % (ny * nx)
        j, i = rest // nx, rest % nx
        for dk, dj, di in ((-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1)):
            kk, jj, ii = k + dk, j + dj, i + di
            if 0 <= kk < nz and 0 <= jj < ny and 0 <= ii < nx and not reached[kk, jj, ii] \
                    and not flags_zyx[kk, jj, ii] & SURFACE:
                reached[kk, jj, ii] = True
                stack[top] = (kk * ny + jj) * nx + ii
                top += 1
    return ~reached


@numba.njit(cache=True)
def _signs(flags_zyx, filled_zyx, out_zyx):
    """Negate the values of nodes inside a solid (enclosed, or on the shell behind their triangle); returns the number
    of enclosed nodes."""
    nz, ny, nx = out_zyx.shape
    n_inside = 0
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                flag = flags_zyx[k, j, i]
                surface = (flag & SURFACE) != 0
                inside = filled_zyx[k, j, i] and not surface
                n_inside += inside
                if flag & SOLID and (inside or (surface and flag & BEHIND)):
                    out_zyx[k, j, i] = -out_zyx[k, j, i]
    return n_inside


@dataclass
class GridBuild:
    """A built grid: values [Z, Y, X] float32 and what the build counted."""

    values_zyx: np.ndarray
    samples: int
    inside_cells: int


def build_grid(mesh: trimesh.Trimesh, solid_faces: np.ndarray, lo: np.ndarray, shape: np.ndarray, resolution: float,
               band: float, shell_half_thickness: float) -> GridBuild:
    """The signed distance of ``mesh`` at nodes ``lo + resolution·(i, j, k)``, ``shape`` nodes along x, y, z, clamped
    to ±``band``; open sheets (faces not in ``solid_faces``) are ``2·shell_half_thickness`` thick."""
    tris = np.ascontiguousarray(mesh.triangles, dtype=np.float64)
    plan = sample_plan(tris, resolution / 2.0)
    shape = np.asarray(shape, dtype=np.int64)
    n = int(np.prod(shape))
    lo = np.asarray(lo, dtype=np.float64)
    best_d2 = np.full(n, np.inf)
    best_face = np.full(n, -1, dtype=np.int32)
    best_code = np.zeros(n, dtype=np.int32)
    samples = _vote(tris, plan.n1, plan.n2, plan.n3, plan.lattice_faces, plan.edge_faces, lo, float(resolution),
                    shape, best_d2, best_face, best_code)
    del best_d2
    feature = feature_transform((best_face >= 0).reshape(tuple(shape)))
    normals = np.ascontiguousarray(mesh.face_normals, dtype=np.float64)
    solid = np.asarray(solid_faces, dtype=np.bool_)
    sx, sy, sz = (int(v) for v in shape)
    flags = np.empty((sz, sy, sx), dtype=np.uint8)
    out = np.empty((sz, sy, sx), dtype=np.float32)
    step = max(1, SLAB_NODES // (sy * sz))
    d2 = np.empty(step * sy * sz)
    nodes = (feature, best_face, best_code, tris, plan.n1, plan.n2, plan.n3, normals, solid, lo, float(resolution))
    del feature, best_face, best_code
    for i0 in range(0, sx, step):  # slabs of x, so that torch takes the square roots (as the arrays did)
        i1 = min(sx, i0 + step)

        def chunk(a: int, b: int, i0: int = i0, nodes: tuple = nodes) -> None:  # x = i0 + a .. i0 + b − 1, into d2
            _slabs_squared(i0 + a, i0 + b, *nodes, d2[a * sy * sz:], flags)

        run_chunks(chunk, i1 - i0)
        torch.sqrt_(torch.from_numpy(d2))
        _slabs_values(i0, i1, d2, flags, float(resolution), float(band), float(shell_half_thickness), out)
    del nodes
    filled = _enclosed(flags)
    n_inside = _signs(flags, filled, out)
    return GridBuild(out, int(samples), int(n_inside))
