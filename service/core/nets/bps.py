"""Basis point set (BPS) encoding of objects, as CGrasp/GrabNet use it (research notes §2).

The feature of an object is, for each of the 4096 fixed basis points, the Euclidean distance to the nearest of the
object's sampled points ('dists' in bps_torch), so input neuron i of the networks belongs to basis row i: use the
basis array exactly as stored. The object is prepared the way CGrasp's inference does it: optional x-mirror (left
hands), centring at the **bounding-box** centre, rotation v → R·v, Loop subdivision until the mesh has at least
2048 vertices, then 2048 **vertices** drawn without replacement by a legacy ``RandomState(seed)`` (seed 100 in
CGrasp) — vertices, not area-weighted samples, and the same points serve h2o distances and RefineNet.

Our own basis (``models/bps/basis.npz``) is built from a fixed seed to match the measured statistics of the official
file: 4096 points in a ball of radius 0.15 m, isotropic directions, radius R·sqrt(u) (density ∝ 1/r, as measured),
stored in scipy kd-tree leaf order (spatially ordered, like the official file). The official ``bps.npz`` loads too.
Regenerate ours byte-identically with ``grasp-service build-bps``.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from service.core.paths import BPS_BASIS_PATH

N_BASIS = 4096
BASIS_RADIUS = 0.15
BASIS_SEED = 20250301
N_OBJECT_POINTS = 2048
OBJECT_SAMPLE_SEED = 100  # CGrasp's np.random.seed(100) per call

DEFAULT_BASIS_PATH = BPS_BASIS_PATH


class BasisError(ValueError):
    """A basis file that is not a [4096, 3] array under the key ``basis``."""


def make_basis(n: int = N_BASIS, radius: float = BASIS_RADIUS, seed: int = BASIS_SEED) -> np.ndarray:
    """Deterministic basis [n, 3] float64: isotropic directions, radius R·sqrt(u), in kd-tree leaf order."""
    rng = np.random.Generator(np.random.PCG64(seed))
    dirs = rng.standard_normal((n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    r = radius * np.sqrt(rng.random(n))
    pts = dirs * r[:, None]
    return kdtree_order(pts)


def kdtree_order(points: np.ndarray, max_rounds: int = 20) -> np.ndarray:
    """Reorder points until scipy's sliding-midpoint kd-tree (leafsize 1) stores them in identity order."""
    pts = np.asarray(points, dtype=np.float64)
    for _ in range(max_rounds):
        perm = cKDTree(pts, leafsize=1, balanced_tree=False).indices
        if np.array_equal(perm, np.arange(len(pts))):
            break
        pts = pts[perm]
    return pts


def write_basis(path: str | Path, basis: np.ndarray) -> str:
    """Write ``basis`` as an npz with the single key ``basis``, byte-reproducibly (fixed zip timestamps); → sha256."""
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(basis, dtype=np.float64), allow_pickle=False)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as zf:
        info = zipfile.ZipInfo("basis.npy", date_time=(1980, 1, 1, 0, 0, 0))
        info.external_attr = 0o644 << 16
        zf.writestr(info, buf.getvalue())
    data = out.getvalue()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(data)
    return hashlib.sha256(data).hexdigest()


def load_basis(path: str | Path = DEFAULT_BASIS_PATH) -> np.ndarray:
    """Read a basis npz (ours or the official ``bps.npz``) → float64 [4096, 3]; refuse anything else."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if "basis" not in f:
                raise BasisError(f"{path}: no 'basis' array (keys: {sorted(f.keys())})")
            basis = np.asarray(f["basis"], dtype=np.float64)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        if isinstance(exc, BasisError):
            raise
        raise BasisError(f"{path}: not a readable npz basis file: {exc}") from exc
    if basis.shape != (N_BASIS, 3) or not np.isfinite(basis).all():
        raise BasisError(f"{path}: basis must be a finite [{N_BASIS}, 3] array, got {basis.shape}")
    return basis


@dataclass(frozen=True)
class PreparedObject:
    """Object points in the network frame and how they were obtained."""

    points: np.ndarray  # [n, 3] float64, bbox-centred, rotated (and mirrored)
    bbox_center: np.ndarray  # [3] the (mirrored) mesh's bbox centre that was subtracted, before rotation
    scale: float  # 1.0 unless the CGrasp >0.3 m rule rescaled the mesh
    n_subdivisions: int


def prepare_object_points(vertices: np.ndarray, faces: np.ndarray, *, rotation: np.ndarray | None = None,
                          mirror: bool = False, n_points: int = N_OBJECT_POINTS, seed: int = OBJECT_SAMPLE_SEED,
                          cgrasp_rescale: bool = False, sampling: str = "vertices") -> PreparedObject:
    """CGrasp's ``load_obj_verts``: mirror x (left), bbox-centre, rotate (v → R·v), Loop-subdivide to ≥ n vertices,
    draw n vertices without replacement with ``RandomState(seed)``.

    ``cgrasp_rescale`` applies CGrasp's rule for big meshes (max raw vertex norm > 0.3 m → scale it to 0.08 m); off
    by default because the service takes metric objects at their true size. ``sampling="surface"`` draws n
    area-weighted surface points (seeded) instead of vertices — an alternative for coarse meshes, not what the
    released networks saw.
    """
    if sampling not in ("vertices", "surface"):
        raise ValueError("sampling must be 'vertices' or 'surface'")
    v = np.asarray(vertices, dtype=np.float64).copy()
    f = np.asarray(faces, dtype=np.int64)
    scale = 1.0
    if cgrasp_rescale:
        max_norm = float(np.linalg.norm(v, axis=1).max())
        if max_norm > 0.3:
            scale = 0.08 / max_norm
            v *= scale
    if mirror:
        v[:, 0] *= -1.0
        f = f[:, [0, 2, 1]]
    center = (v.max(0) + v.min(0)) / 2.0
    v -= center
    if rotation is not None:
        v = v @ np.asarray(rotation, dtype=np.float64).T
    mesh = trimesh.Trimesh(v, f, process=False)
    if sampling == "surface":
        pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
        return PreparedObject(points=np.asarray(pts, dtype=np.float64), bbox_center=center, scale=scale,
                              n_subdivisions=0)
    n_sub = 0
    while len(mesh.vertices) < n_points:
        if len(mesh.faces) == 0:
            raise ValueError("cannot sample object points from a mesh without faces")
        mesh = mesh.subdivide_loop()
        n_sub += 1
    pts = np.asarray(mesh.vertices, dtype=np.float64)
    idx = np.random.RandomState(seed).choice(len(pts), n_points, replace=False)
    return PreparedObject(points=pts[idx], bbox_center=center, scale=scale, n_subdivisions=n_sub)


def encode(points: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """BPS 'dists': distance from each basis point to its nearest object point; [N,3] → [4096] or [B,N,3] → [B,4096]."""
    pts = np.asarray(points, dtype=np.float64)
    single = pts.ndim == 2
    batch = pts[None] if single else pts
    out = np.empty((len(batch), len(basis)), dtype=np.float64)
    for i, cloud in enumerate(batch):
        out[i], _ = cKDTree(cloud).query(basis, k=1)
    return out[0] if single else out


def encode_mesh(vertices: np.ndarray, faces: np.ndarray, basis: np.ndarray,
                **kwargs: Any) -> tuple[np.ndarray, PreparedObject]:
    """Prepare a mesh as CGrasp does and BPS-encode it → ([4096] float64 distances, the prepared points)."""
    prepared = prepare_object_points(vertices, faces, **kwargs)
    return encode(prepared.points, basis), prepared


def model_card(sha256: str, basis: np.ndarray, seed: int = BASIS_SEED) -> dict:
    """The JSON model card for our basis file: what it is, how it was made, and its checksums and statistics."""
    norms = np.linalg.norm(basis, axis=1)
    return {
        "name": "bps-basis-4096",
        "what": "Basis point set for CGrasp/GrabNet-style object encoding: 4096 points in a ball of radius 0.15 m.",
        "file": "basis.npz", "key": "basis", "shape": list(basis.shape), "dtype": "float64", "units": "metres",
        "how_made": {
            "command": "grasp-service build-bps --out models/bps/basis.npz",
            "function": "service.core.nets.bps.make_basis",
            "seed": seed, "rng": "numpy PCG64",
            "distribution": "isotropic directions (normalised Gaussians), radius 0.15*sqrt(u), u~U[0,1) "
                            "(density ∝ 1/r, matching the measured radial CDF of the official file)",
            "order": "scipy cKDTree(leafsize=1, balanced_tree=False) leaf order, iterated to a fixed point",
            "data": "none",
        },
        "licence": "Apache-2.0 (generated by this project)",
        "sha256": sha256,
        "array_sha256": hashlib.sha256(np.ascontiguousarray(basis, dtype=np.float64).tobytes()).hexdigest(),
        "stats": {"max_norm": float(norms.max()), "min_norm": float(norms.min()), "mean_norm": float(norms.mean()),
                  "fraction_within_half_radius": float((norms < BASIS_RADIUS / 2).mean())},
        "compatible_with": "the official GrabNet/CGrasp bps.npz loads through service.core.nets.bps.load_basis as "
                           "well; networks must be used with the basis they were trained with",
    }


def build_basis_file(path: str | Path = DEFAULT_BASIS_PATH, seed: int = BASIS_SEED) -> dict:
    """Regenerate the basis file and its model card (``<stem>.json`` beside it); returns the card."""
    basis = make_basis(seed=seed)
    sha = write_basis(path, basis)
    card = model_card(sha, basis, seed)
    Path(path).with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    return card
