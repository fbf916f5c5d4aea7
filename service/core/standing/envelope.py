"""The reach envelope: balanced reaching bodies of the reach data set, each reduced to where it stands.

Each record is one body whose right wrist reaches a target with the arm along a direction (elevation ``e``, degrees
above the horizontal of the wrist→elbow vector), in units of the body's height ``H``: its wrist height ``h``/H, and
for every cell of a grid of height slabs (``SLAB``·H thick, from the floor) × lateral bins, the nearest and farthest
distance (/H) of the body's parts other than the reaching arm along the arm's floor direction from the wrist
(positive towards the body, NaN where the body has no part). Lateral offsets are measured along z × u (u the arm's
floor direction); a left arm mirrors them. ``grasp-service build-reach-envelope`` makes the file from
``datasets/reaches``; its model card sits beside it."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from service.core.paths import REACH_ENVELOPE_PATH

FORMAT = 1
SLAB = 0.05  # slab thickness / H
SLABS = 25  # slabs from the floor up to 1.25 H
LATERAL_EDGES = (-0.1, 0.1)  # /H: three lateral bins, right of the arm line, on it, left of it (outer bins open)
LATERAL_LINES = (-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3)  # /H: where the receptacle is sampled across the bins
HEIGHT_SCALE = 0.03  # /H: the neighbours' metric counts this much wrist height ...
ELEVATION_SCALE_DEG = 6.0  # ... as much as this much arm elevation


def line_bins() -> list[tuple[int, ...]]:
    """The lateral bins each sampling line counts for: a line on a bin edge counts for both bins."""
    edges = np.asarray(LATERAL_EDGES)
    out = []
    for y in LATERAL_LINES:
        lo = int(np.searchsorted(edges, y, side="left"))
        hi = int(np.searchsorted(edges, y, side="right"))
        out.append(tuple(range(lo, hi + 1)))
    return out


def lateral_bin(lat: np.ndarray) -> np.ndarray:
    """The lateral bin (0, 1, 2) of offsets /H."""
    return np.searchsorted(np.asarray(LATERAL_EDGES), lat, side="right")


@dataclass(frozen=True)
class ReachEnvelope:
    """The records of the envelope (see the module's docstring)."""

    height: np.ndarray  # [N] wrist height / H
    elevation_deg: np.ndarray  # [N]
    near: np.ndarray  # [N, SLABS, 3] nearest body part along the arm's floor direction / H (NaN: none)
    far: np.ndarray  # [N, SLABS, 3] farthest
    lean_deg: np.ndarray  # [N] trunk lean (pelvis→neck to the vertical)
    body_height_m: np.ndarray  # [N]
    tree: cKDTree = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        points = np.column_stack([self.height / HEIGHT_SCALE, self.elevation_deg / ELEVATION_SCALE_DEG])
        object.__setattr__(self, "tree", cKDTree(points))

    def __len__(self) -> int:
        return len(self.height)

    def neighbours(self, height: np.ndarray, elevation_deg: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` records nearest to each query (wrist height /H [Q], elevation [Q]) in the metric that counts
        ``HEIGHT_SCALE`` of H as much as ``ELEVATION_SCALE_DEG``: indices [Q, k] and distances [Q, k]."""
        q = np.column_stack([np.asarray(height) / HEIGHT_SCALE, np.asarray(elevation_deg) / ELEVATION_SCALE_DEG])
        dist, idx = self.tree.query(q, k=[i + 1 for i in range(min(k, len(self)))])
        return idx, dist


def load_envelope(path: Path = REACH_ENVELOPE_PATH) -> ReachEnvelope:
    """Read an envelope file written by :func:`save_envelope`; refuse another format."""
    with np.load(path) as z:
        if int(z["format"]) != FORMAT or z["near"].shape[1:] != (SLABS, 3):
            raise ValueError(f"{path} is not a reach envelope of format {FORMAT}")
        return ReachEnvelope(height=z["height"].astype(np.float64), elevation_deg=z["elevation_deg"].astype(np.float64),
                             near=z["near"].astype(np.float32), far=z["far"].astype(np.float32),
                             lean_deg=z["lean_deg"].astype(np.float64),
                             body_height_m=z["body_height_m"].astype(np.float64))


def save_envelope(path: Path, env: ReachEnvelope) -> None:
    """Write an envelope (float16 distances, compressed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, format=np.int64(FORMAT), height=env.height.astype(np.float32),
                        elevation_deg=env.elevation_deg.astype(np.float32), near=env.near.astype(np.float16),
                        far=env.far.astype(np.float16), lean_deg=env.lean_deg.astype(np.float32),
                        body_height_m=env.body_height_m.astype(np.float32))
