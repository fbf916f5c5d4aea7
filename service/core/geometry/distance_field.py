"""A receptacle's signed distance on a regular grid: built once per mesh, sampled trilinearly and differentiably in
torch, so an optimiser can push hundreds of body vertices out of furniture at every iteration on a CPU.

Real receptacles are rarely watertight: a shelf unit is many boxes that overlap at the joints, meshes have cracks
at T-junctions, scanned furniture has open sheets. So the inside is decided on voxels, not on the mesh:

1. distance ``d`` of every grid node to the surface (dense surface samples and a distance transform, see below);
2. **surface** nodes: ``d ≤ resolution`` — a closed voxel shell around every closed part, sealing cracks smaller
   than a cell;
3. **inside**: nodes enclosed by the surface shell (``scipy.ndimage.binary_fill_holes``), i.e. the interiors of
   closed parts (and of closed cabinets: a body cannot be in there either);
4. signed distance: ``−d`` inside, ``+d`` outside; on the surface shell the sign comes from the outward normal of
   the nearest face where that face bounds a solid (:func:`closed_faces`), and open sheets count as
   ``2 · shell_half_thickness`` thick: ``d − shell_half_thickness``.

Values are clamped to ``±band`` (far from the surface only the sign matters to a penetration loss). They carry
an error of about half the sample spacing plus trilinear interpolation, and, within one cell of convex edges, the
sign of the nearest sample's face; reported metrics use exact distances instead (:mod:`service.core.geometry.sdf`).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numba
import numpy as np
import torch
import trimesh

from service.core.geometry.distance_grid import build_grid
from service.core.geometry.mesh import part_labels, watertight_parts


@dataclass(frozen=True)
class DistanceFieldReport:
    resolution_m: float
    shape: tuple[int, int, int]  # nodes along x, y, z
    parts: int  # connected parts of the mesh
    inside_cells: int
    samples: int
    solid_faces: int
    open_faces: int
    band_m: float
    build_ms: float

    def as_dict(self) -> dict:
        return asdict(self)


def surface_points(mesh: trimesh.Trimesh, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic surface samples at most about ``spacing`` apart: on every triangle a lattice along its two
    edges from vertex a (as many steps as each edge needs), plus points along the third edge. Returns the points
    and the index of the face each lies on."""
    tris = np.asarray(mesh.triangles)
    ab, ac, bc = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0], tris[:, 2] - tris[:, 1]
    n1 = np.maximum(np.ceil(np.linalg.norm(ab, axis=1) / spacing).astype(int), 1)
    n2 = np.maximum(np.ceil(np.linalg.norm(ac, axis=1) / spacing).astype(int), 1)
    n3 = np.maximum(np.ceil(np.linalg.norm(bc, axis=1) / spacing).astype(int), 1)
    points, faces = [], []
    for a, b in np.unique(np.stack([n1, n2], 1), axis=0):
        idx = np.flatnonzero((n1 == a) & (n2 == b))
        u, v = np.meshgrid(np.arange(a + 1) / a, np.arange(b + 1) / b, indexing="ij")
        keep = (u + v) <= 1.0 + 1e-9
        u, v = u[keep], v[keep]
        pts = tris[idx, None, 0] + u[None, :, None] * ab[idx, None] + v[None, :, None] * ac[idx, None]
        points.append(pts.reshape(-1, 3))
        faces.append(np.repeat(idx, len(u)))
    for c in np.unique(n3):  # the edge b→c, which the lattice only touches at its ends
        idx = np.flatnonzero(n3 == c)
        w = np.arange(1, c) / c
        if len(w):
            points.append((tris[idx, None, 1] + w[None, :, None] * bc[idx, None]).reshape(-1, 3))
            faces.append(np.repeat(idx, len(w)))
    return np.vstack(points), np.concatenate(faces)


def closed_faces(mesh: trimesh.Trimesh, max_thickness: float = 1.0, labels: np.ndarray | None = None) -> np.ndarray:
    """True for faces taken to bound a solid: faces of a watertight connected part, and faces with geometry
    behind them (a ray from the face against its normal hits the mesh within ``max_thickness``) — a part cracked
    by T-junctions or overlapping its neighbours still has its other side there. Open sheets see nothing behind.

    (Counting entries and exits along the ray would be exact for clean meshes, but overlapping parts share
    coplanar faces that a ray engine reports once, which breaks the count.)"""
    labels = part_labels(mesh) if labels is None else labels
    out = watertight_parts(mesh.faces, labels)[labels]
    rest = np.flatnonzero(~out)
    if len(rest):
        n = mesh.face_normals[rest]
        origins = mesh.triangles_center[rest] - 1e-6 * n
        _, ray, loc = mesh.ray.intersects_id(origins, -n, multiple_hits=False, return_locations=True)
        near = np.linalg.norm(loc - origins[ray], axis=1) <= max_thickness
        out[rest[ray[near]]] = True
    return out


REPORT_NUMBERS = ("resolution_m", "parts", "inside_cells", "samples", "solid_faces", "open_faces", "band_m",
                  "build_ms")
FIELD_VERSION = 1  # the build's; part of the keys of stored fields, so a changed build never reads older files


class ReceptacleDistanceField:
    """Signed distance to a mesh on a grid covering its bounds plus ``band`` (cropped to ``region`` if given)."""

    def __init__(self, mesh: trimesh.Trimesh, *, resolution: float = 0.01, band: float = 0.10,
                 shell_half_thickness: float = 0.01, region: tuple[np.ndarray, np.ndarray] | None = None,
                 max_cells: int = 12_000_000, labels: np.ndarray | None = None) -> None:
        """``labels``: the connected part of every face of ``mesh`` when the caller has them (else computed)."""
        t0 = time.perf_counter()
        lo = np.asarray(mesh.bounds[0], dtype=np.float64) - band
        hi = np.asarray(mesh.bounds[1], dtype=np.float64) + band
        if region is not None:
            lo, hi = np.maximum(lo, region[0]), np.minimum(hi, region[1])
            if np.any(hi <= lo):
                raise ValueError("the region does not overlap the mesh")
        cells = np.prod((hi - lo) / resolution)
        if cells > max_cells:  # coarsen rather than run out of memory on a huge receptacle
            resolution *= float((cells / max_cells) ** (1 / 3))
        shape = np.maximum(np.ceil((hi - lo) / resolution).astype(int) + 1, 2)
        hi = lo + (shape - 1) * resolution
        self.lo, self.hi, self.resolution, self.band = lo, hi, resolution, band

        labels = part_labels(mesh) if labels is None else labels
        solid_faces = closed_faces(mesh, labels=labels)
        built = build_grid(mesh, solid_faces, lo, shape, resolution, band, shell_half_thickness)
        parts = len(np.unique(labels))

        self._set_volume(built.values_zyx)
        self.report = DistanceFieldReport(
            resolution_m=float(resolution), shape=tuple(int(s) for s in shape), parts=parts,
            inside_cells=built.inside_cells, samples=built.samples, solid_faces=int(solid_faces.sum()),
            open_faces=int((~solid_faces).sum()), band_m=band, build_ms=1000.0 * (time.perf_counter() - t0))

    def _set_volume(self, values_zyx: np.ndarray) -> None:
        # grid_sample wants [N, C, D, H, W] with coordinates ordered (x → W, y → H, z → D)
        self._volume = torch.from_numpy(values_zyx)[None, None]
        self._lo = torch.as_tensor(self.lo, dtype=torch.float32)
        self._span = torch.as_tensor(self.hi - self.lo, dtype=torch.float32)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The field as named arrays (for :class:`~service.core.cache.DiskCache`); :meth:`from_arrays` inverts it."""
        report = self.report.as_dict()
        return {"values_zyx": self.values_zyx, "lo": self.lo, "hi": self.hi,
                "scalars": np.array([self.resolution, self.band]),
                "report": np.array([report[k] for k in REPORT_NUMBERS], dtype=np.float64),
                "shape": np.asarray(report["shape"], dtype=np.int64)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> ReceptacleDistanceField:
        values = np.ascontiguousarray(arrays["values_zyx"], dtype=np.float32)
        shape = tuple(int(s) for s in arrays["shape"])
        if values.shape != shape[::-1]:
            raise ValueError(f"grid of shape {values.shape} for nodes {shape}")
        field = cls.__new__(cls)
        field.lo, field.hi = np.asarray(arrays["lo"], dtype=np.float64), np.asarray(arrays["hi"], dtype=np.float64)
        field.resolution, field.band = (float(v) for v in arrays["scalars"])
        numbers = dict(zip(REPORT_NUMBERS, arrays["report"].tolist(), strict=True))
        field.report = DistanceFieldReport(shape=shape, **{k: v if k.endswith("_m") or k == "build_ms" else int(v)
                                                           for k, v in numbers.items()})
        field._set_volume(values)
        return field

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distances [...] of points [..., 3] (metres); differentiable in the points."""
        shape = points.shape[:-1]
        p = points.reshape(1, 1, 1, -1, 3).to(self._volume.dtype)
        g = 2.0 * (p - self._lo) / self._span - 1.0
        out = torch.nn.functional.grid_sample(self._volume.to(p.device), g, mode="bilinear",
                                              padding_mode="border", align_corners=True)
        return out.reshape(shape).to(points.dtype)

    @property
    def values_zyx(self) -> np.ndarray:
        """The grid's signed distances, z first: [Z, Y, X], node [k, j, i] at lo + resolution·(i, j, k) (a
        contiguous float32 view)."""
        return self._volume[0, 0].numpy()

    def value_and_gradient(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances [P] of points [P, 3] and their gradients [P, 3], float64 (the same trilinear as
        :meth:`__call__`, compiled: for callers that want both without autograd)."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        values, gradients = np.empty(len(p)), np.empty((len(p), 3))
        trilinear_batch(p, self.values_zyx, np.asarray(self.lo, dtype=np.float64), 1.0 / self.resolution, values,
                        gradients)
        return values, gradients

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """NumPy convenience wrapper of :meth:`__call__`."""
        with torch.no_grad():
            return self(torch.as_tensor(np.asarray(points, dtype=np.float32))).numpy()


@dataclass(frozen=True)
class ForbiddenGrid:
    """A signed-distance grid (trilinear, clamped at its border) that the snap and the polish keep vertices out of,
    with the map from the hand's frame to the grid's: world = (x mirrored if ``mirror_x``) + ``origin``."""

    volume: np.ndarray  # float32 [Z, Y, X], z first as torch's grid_sample takes it (empty: nothing forbidden)
    lo: np.ndarray  # [3] world position of node (0, 0, 0)
    inv_res: float
    mirror_x: bool
    origin: np.ndarray

    @classmethod
    def none(cls) -> ForbiddenGrid:
        return cls(np.zeros((0, 0, 0), np.float32), np.zeros(3), 1.0, False, np.zeros(3))

    @classmethod
    def of(cls, field: ReceptacleDistanceField | None, *, mirror_x: bool, origin: np.ndarray) -> ForbiddenGrid:
        """The grid of ``field`` (None: nothing forbidden) seen from a frame with world = (x mirrored if
        ``mirror_x``) + ``origin``."""
        if field is None:
            return cls.none()
        return cls(field.values_zyx, field.lo, 1.0 / field.resolution, mirror_x, np.asarray(origin, np.float64))

    def arrays(self) -> tuple:
        """The fields in the kernels' argument order."""
        return self.volume, self.lo, self.inv_res, self.mirror_x, self.origin


@numba.njit(cache=True)
def trilinear(x: float, y: float, z: float, volume: np.ndarray, lo: np.ndarray, inv_res: float) -> float:
    """The grid's value at (x, y, z): trilinear between nodes, coordinates clamped to the grid (as ``grid_sample``
    with border padding and aligned corners)."""
    return trilinear_gradient(x, y, z, volume, lo, inv_res)[0]


@numba.njit(cache=True)
def trilinear_gradient(x: float, y: float, z: float, volume: np.ndarray, lo: np.ndarray, inv_res: float
                       ) -> tuple[float, float, float, float]:
    """:func:`trilinear`'s value and its gradient in (x, y, z) → (value, ∂x, ∂y, ∂z); the gradient is zero along
    an axis where the point is past the grid's border (as ``grid_sample``'s with border padding)."""
    nz, ny, nx = volume.shape
    q = ((x - lo[0]) * inv_res, (y - lo[1]) * inv_res, (z - lo[2]) * inv_res)
    n = (nx, ny, nz)
    qc = np.empty(3)
    live = np.empty(3)
    idx = np.empty(3, np.int64)
    for a in range(3):
        qc[a] = min(max(q[a], 0.0), n[a] - 1.0)
        live[a] = 1.0 if 0.0 < q[a] < n[a] - 1.0 else 0.0
        idx[a] = min(int(qc[a]), n[a] - 2)
    ux, uy, uz = qc[0] - idx[0], qc[1] - idx[1], qc[2] - idx[2]
    val, gx, gy, gz = 0.0, 0.0, 0.0, 0.0
    for di in range(2):
        wx, sx = (ux, 1.0) if di else (1.0 - ux, -1.0)
        for dj in range(2):
            wy, sy = (uy, 1.0) if dj else (1.0 - uy, -1.0)
            for dk in range(2):
                wz, sz = (uz, 1.0) if dk else (1.0 - uz, -1.0)
                c = volume[idx[2] + dk, idx[1] + dj, idx[0] + di]
                val += wx * wy * wz * c
                gx += sx * wy * wz * c
                gy += wx * sy * wz * c
                gz += wx * wy * sz * c
    return val, gx * inv_res * live[0], gy * inv_res * live[1], gz * inv_res * live[2]


@numba.njit(cache=True)
def trilinear_batch(points: np.ndarray, volume: np.ndarray, lo: np.ndarray, inv_res: float, values: np.ndarray,
                    gradients: np.ndarray) -> None:
    """:func:`trilinear_gradient` of each point [P, 3] into values [P] and gradients [P, 3]."""
    for i in range(points.shape[0]):
        values[i], gradients[i, 0], gradients[i, 1], gradients[i, 2] = trilinear_gradient(
            points[i, 0], points[i, 1], points[i, 2], volume, lo, inv_res)
