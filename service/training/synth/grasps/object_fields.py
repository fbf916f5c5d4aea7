"""What the synthesiser knows of an object: a signed-distance grid for the optimisation (trilinear, differentiable;
the core's compiled distance grid), surface samples where approaches start, and the closest surface points with
smooth normals for the contacts of finished grasps."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from scipy.spatial import cKDTree

from service.core.geometry.distance_field import closed_faces
from service.core.geometry.distance_grid import build_grid
from service.core.geometry.sdf import MeshSDF
from service.core.geometry.triangles import closest_points
from service.core.vectors import unit


class SDFGrid:
    """Signed distance (negative inside) and outward normals on a regular grid around a mesh, sampled trilinearly
    in torch (differentiable in the query points). Built by the core's compiled distance grid, so open sheets (a
    non-watertight object) are thin shells rather than sign errors; with ``exact`` (a watertight mesh's exact SDF)
    the nodes within ``exact_band`` voxels of the surface take its values, as the build's nearest-sample
    distances can be millimetres off next to edges. Outside the grid: the border value plus the distance to the
    grid box."""

    def __init__(self, mesh: trimesh.Trimesh, margin: float = 0.04, max_cells: int = 60, min_voxel: float = 0.002,
                 n_samples: int = 20_000, seed: int = 0, shell_half_thickness: float = 0.001,
                 exact: MeshSDF | None = None, exact_band: float = 2.0) -> None:
        lo, hi = mesh.bounds[0] - margin, mesh.bounds[1] + margin
        voxel = max(min_voxel, float((hi - lo).max()) / max_cells)
        shape = np.ceil((hi - lo) / voxel).astype(int) + 1
        hi = lo + (shape - 1) * voxel
        self.lo, self.hi, self.voxel, self.shape = lo, hi, voxel, tuple(int(s) for s in shape)
        self.surface = SurfaceSamples(mesh, n_samples, seed)
        band = float(np.linalg.norm(hi - lo))  # no clamping inside the box
        sdf_zyx = build_grid(mesh, closed_faces(mesh, max_thickness=band), lo, shape, voxel, band,
                             shell_half_thickness).values_zyx
        if exact is not None:
            k, j, i = np.nonzero(np.abs(sdf_zyx) < exact_band * voxel)
            sdf_zyx[k, j, i] = exact.signed_distance(lo + voxel * np.stack([i, j, k], 1))
        g = np.stack(np.gradient(sdf_zyx.astype(np.float64), voxel), 0)[::-1]  # d/dx, d/dy, d/dz over [z, y, x]
        g /= np.maximum(np.linalg.norm(g, axis=0, keepdims=True), 1e-9)
        # grid_sample wants [N, C, D, H, W] with (x, y, z) ↔ (W, H, D): the grid is already [z, y, x]
        self._sdf = torch.from_numpy(np.ascontiguousarray(sdf_zyx, dtype=np.float32))[None, None]
        self._normal = torch.as_tensor(np.ascontiguousarray(g), dtype=torch.float32)[None]
        self._lo = torch.as_tensor(lo, dtype=torch.float32)
        self._hi = torch.as_tensor(hi, dtype=torch.float32)

    def _coords(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pc = torch.maximum(torch.minimum(p, self._hi), self._lo)
        outside = (p - pc).norm(dim=-1)
        g = 2 * (pc - self._lo) / (self._hi - self._lo) - 1
        return g.reshape(1, 1, 1, -1, 3), outside

    def __call__(self, p: torch.Tensor) -> torch.Tensor:
        """Signed distance at points [..., 3] → [...]."""
        g, outside = self._coords(p.reshape(-1, 3))
        d = F.grid_sample(self._sdf, g, mode="bilinear", padding_mode="border", align_corners=True)
        return (d.reshape(-1) + outside).reshape(p.shape[:-1])

    def normal(self, p: torch.Tensor) -> torch.Tensor:
        """Outward unit normal (normalised SDF gradient) at points [..., 3] → [..., 3]."""
        g, _ = self._coords(p.reshape(-1, 3))
        n = F.grid_sample(self._normal, g, mode="bilinear", padding_mode="border", align_corners=True)
        n = n.reshape(3, -1).T
        return (n / n.norm(dim=-1, keepdim=True).clamp_min(1e-9)).reshape(p.shape)


class SurfaceSamples:
    """Area-weighted surface samples (with the mesh's vertices) and their normals: where approaches start."""

    def __init__(self, mesh: trimesh.Trimesh, n: int, seed: int = 0) -> None:
        pts, fid = trimesh.sample.sample_surface(mesh, n, seed=seed)
        self.points = np.concatenate([np.asarray(mesh.vertices), pts])
        vn = np.asarray(mesh.vertex_normals)
        self.normals = np.concatenate([vn, np.asarray(mesh.face_normals)[fid]])


class MeshNormals:
    """Closest points on a mesh and smooth (Phong) normals there, interpolated from the area-weighted vertex
    normals: deterministic, and the bisector at a sharp edge (a contact's normal at an edge is otherwise whichever
    face happens to be nearest). Candidate faces come from a kd-tree of face centroids."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.tris = np.asarray(mesh.triangles, dtype=np.float64)
        self.vn = np.asarray(mesh.vertex_normals, dtype=np.float64)[np.asarray(mesh.faces)]  # [F,3,3]
        self.tree = cKDTree(self.tris.mean(1))
        self.k = min(16, len(self.tris))

    def closest(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points [N,3] (among the ``k`` faces with the nearest centroids) and their normals."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        _, fi = self.tree.query(p, k=self.k, workers=1)
        fi = fi.reshape(len(p), -1)
        t = self.tris[fi]  # [N,k,3,3]
        q, bary = (x.numpy() for x in closest_points(torch.as_tensor(p[:, None]), torch.as_tensor(t)))
        d = np.linalg.norm(q - p[:, None], axis=-1)
        j = d.argmin(1)
        rows = np.arange(len(p))
        n = (bary[rows, j][..., None] * self.vn[fi[rows, j]]).sum(1)
        return q[rows, j], unit(n)
