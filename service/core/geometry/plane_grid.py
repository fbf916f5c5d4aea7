"""A signed distance for the polish and the snap: the tangent plane of the surface sample nearest a point's voxel.

A voxel grid around the surface holds, per node, the index of the surface sample nearest the node; a point's signed
distance is its distance to that sample's tangent plane (n·x − n·s, negative inside), and the sample's outward
normal comes with it. Two gathers and a dot product: cheap, differentiable in the points, and within a fraction of a
millimetre of the true distance near a smooth surface, which is where the polish and the snap look. Points off the
grid find an extra plane 0·x = −1: 1 m out, with a zero normal.

The same lookup is written twice: in torch (:meth:`PlaneGrid.__call__`, batched and differentiable, for gradient
steps) and as a scalar numba function (:func:`plane_signed`, for the compiled snap and polish steps).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np
import torch

from service.core.parallel import query_chunks

if TYPE_CHECKING:
    from pykdtree.kdtree import KDTree


@dataclass(eq=False)
class PlaneGrid:
    """Nearest-sample planes on a ring-padded voxel grid (see the module docstring). Call it on points [..., 3] →
    (signed distance [...], outward normal [..., 3])."""

    grid: np.ndarray  # int32 [cells]: plane index per cell (ring cells: the far plane)
    normals: np.ndarray  # float32 [planes, 3]
    offsets: np.ndarray  # float32 [planes]: n·x = offset on the plane
    shift: np.ndarray  # float32 [3]: a point's ring-grid coordinates are round(x / resolution + shift) ...
    hi: np.ndarray  # float32 [3]: ... clamped to [0, hi]
    strides: np.ndarray  # int64 [3]: cell number = coordinates · strides
    resolution: float

    @classmethod
    def from_samples(cls, samples: np.ndarray, normals: np.ndarray, resolution: float = 0.0025,
                     band: float = 0.04, tree: KDTree | None = None) -> PlaneGrid:
        """The grid of surface ``samples`` [S, 3] with outward ``normals`` [S, 3], ``band`` around them;
        ``tree`` (a kd-tree of the samples with ``query(points, k=1)``) is built if not given."""
        s = np.asarray(samples, dtype=np.float64)
        if tree is None:
            from pykdtree.kdtree import KDTree

            tree = KDTree(np.ascontiguousarray(s), leafsize=16)
        lo = s.min(0) - band
        shape = np.ceil((s.max(0) + band - lo) / resolution).astype(np.int64) + 1
        axes = [lo[i] + resolution * np.arange(shape[i]) for i in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        _, nearest = query_chunks(tree, nodes, k=1)
        grid = np.pad(nearest.astype(np.int32).reshape(shape), 1, constant_values=len(s)).reshape(-1)
        n = np.vstack([np.asarray(normals, dtype=np.float32), np.zeros((1, 3), np.float32)])
        offsets = np.append((s.astype(np.float32) * n[:-1]).sum(-1), np.float32(-1.0)).astype(np.float32)
        return cls(grid=grid, normals=n, offsets=offsets, shift=(1.0 - lo / resolution).astype(np.float32),
                   hi=(shape + 1).astype(np.float32),
                   strides=np.array([(shape[1] + 2) * (shape[2] + 2), shape[2] + 2, 1], dtype=np.int64),
                   resolution=float(resolution))

    def outside_where(self, outside: Callable[[np.ndarray], np.ndarray], margin: float = 0.001) -> PlaneGrid:
        """This grid with the nodes its planes put more than ``margin`` inside, but that ``outside`` (points [N, 3] →
        bool [N]) calls outside, given their plane turned around. Beyond an open mesh's edge a wall's plane goes on
        through open space; the inside test knows better."""
        n_samples = len(self.normals) - 1  # (the last plane is the far one)
        cell = np.arange(len(self.grid))
        padded = self.hi.astype(np.int64) + 1
        ijk = np.stack([cell // self.strides[0], (cell // self.strides[1]) % padded[1], cell % self.strides[1]], 1)
        nodes = (ijk - self.shift.astype(np.float64)) * self.resolution
        f = self.grid
        live = np.flatnonzero(f < n_samples)
        plane = (nodes[live] * self.normals[f[live]]).sum(1) - self.offsets[f[live]]
        claimed = live[plane < -margin]
        turned = claimed[np.asarray(outside(nodes[claimed]), dtype=bool)]
        grid = self.grid.copy()
        grid[turned] += n_samples + 1  # the turned copies follow the far plane
        return PlaneGrid(grid=grid, normals=np.vstack([self.normals, -self.normals[:n_samples]]),
                         offsets=np.concatenate([self.offsets, -self.offsets[:n_samples]]), shift=self.shift,
                         hi=self.hi, strides=self.strides, resolution=self.resolution)

    @classmethod
    def half_space(cls, normal: np.ndarray, offset: float) -> PlaneGrid:
        """One plane everywhere: signed distance n·x − offset (``normal`` unit, outward)."""
        return cls(grid=np.zeros(27, np.int32), normals=np.asarray(normal, np.float32).reshape(1, 3),
                   offsets=np.array([offset], np.float32), shift=np.ones(3, np.float32),
                   hi=np.full(3, 2.0, np.float32), strides=np.array([9, 3, 1], dtype=np.int64), resolution=1.0)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The grid as named arrays (for :class:`~service.core.cache.DiskCache`); :meth:`from_arrays` inverts it."""
        return {"grid": self.grid, "normals": self.normals, "offsets": self.offsets, "shift": self.shift,
                "hi": self.hi, "strides": self.strides, "resolution": np.array(self.resolution)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> PlaneGrid:
        return cls(grid=np.ascontiguousarray(arrays["grid"], dtype=np.int32),
                   normals=np.ascontiguousarray(arrays["normals"], dtype=np.float32),
                   offsets=np.ascontiguousarray(arrays["offsets"], dtype=np.float32),
                   shift=np.asarray(arrays["shift"], dtype=np.float32), hi=np.asarray(arrays["hi"], dtype=np.float32),
                   strides=np.asarray(arrays["strides"], dtype=np.int64), resolution=float(arrays["resolution"]))

    def __post_init__(self) -> None:
        self._grid_t = torch.from_numpy(self.grid)
        self._normals_t = torch.from_numpy(self.normals)
        self._offsets_t = torch.from_numpy(self.offsets)
        self._shift_t, self._hi_t = torch.from_numpy(self.shift), torch.from_numpy(self.hi)
        self._wide = len(self.grid) > 2**24  # cell numbers past float32's exact integers
        self._strides_t = torch.from_numpy(self.strides).to(torch.float64 if self._wide else torch.float32)
        self._repeated = (self._shift_t, self._hi_t)  # repeated for the most points yet; fewer points use views
        # for plane_signed: normal and offset side by side (one cache line per lookup)
        planes = np.ascontiguousarray(np.hstack([self.normals, self.offsets[:, None]]), dtype=np.float32)
        self._arrays = (self.grid, planes, self.shift.astype(np.float64), self.hi.astype(np.float64), self.strides,
                        1.0 / self.resolution)

    def __call__(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # flat [N·3] operands (shift, hi repeated per point): broadcasting over a last axis of 3 is slow
        x = p.detach().reshape(-1)
        if x.dtype != torch.float32:
            x = x.float()
        shift_r, hi_r = self._repeated
        if x.numel() > shift_r.numel():
            shift_r, hi_r = self._shift_t.repeat(x.numel() // 3), self._hi_t.repeat(x.numel() // 3)
            self._repeated = shift_r, hi_r
        ijk = torch.add(shift_r[:x.numel()], x, alpha=1.0 / self.resolution).round_().clamp_min_(0.0)
        torch.minimum(ijk, hi_r[:x.numel()], out=ijk)
        ijk = ijk.view(-1, 3)
        cell = ((ijk.double() if self._wide else ijk) @ self._strides_t).long().clamp_(0, len(self.grid) - 1)
        found = self._grid_t.index_select(0, cell)  # (index_select: several times faster than advanced indexing)
        n = self._normals_t.index_select(0, found).view(p.shape)
        if n.dtype != p.dtype:
            n = n.to(p.dtype)
        plane = torch.linalg.vecdot(p, n) - self._offsets_t.index_select(0, found).view(p.shape[:-1])
        return plane, n

    def arrays(self) -> tuple:
        """The fields :func:`plane_signed` takes, in its order."""
        return self._arrays


@numba.njit(cache=True, inline="always")
def plane_signed(x: float, y: float, z: float, grid: np.ndarray, planes: np.ndarray, shift: np.ndarray, hi: np.ndarray,
                 strides: np.ndarray, inv_res: float) -> tuple[float, int]:
    """:meth:`PlaneGrid.__call__` for one point → (signed distance, plane index); ``planes`` [P, 4] holds each
    plane's normal and offset."""
    i = int(min(max(np.rint(shift[0] + x * inv_res), 0.0), hi[0]))
    j = int(min(max(np.rint(shift[1] + y * inv_res), 0.0), hi[1]))
    k = int(min(max(np.rint(shift[2] + z * inv_res), 0.0), hi[2]))
    cell = min(max(i * strides[0] + j * strides[1] + k * strides[2], 0), len(grid) - 1)
    f = grid[cell]
    return x * planes[f, 0] + y * planes[f, 1] + z * planes[f, 2] - planes[f, 3], f
