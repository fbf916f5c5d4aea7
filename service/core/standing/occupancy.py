"""Where the receptacle and obstacles stand around an object, in the envelope's cells: for each floor direction u
from the object, each height slab and lateral bin (:mod:`~service.core.standing.envelope`, scaled to the body's
height), which distances along u are occupied.

Two vertical rays at each sample point (up from just below the floor, down from the top slab) give the lowest and
highest surface above it; everything between counts as occupied. That is exact for a table top (the space under it
stays free, so feet and knees may go there) and conservative for stacked parts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core.geometry.scene import ObstacleScene
from service.core.standing.envelope import LATERAL_LINES, SLAB, SLABS, line_bins

BELOW_FLOOR_M = 0.01


@dataclass(frozen=True)
class Occupancy:
    """Occupied samples along each floor direction: ``counts`` [A, SLABS, 3, R + 1] is the running count of occupied
    samples at distances ``start_m + i·step_m`` (i < R) from the object's vertical axis, per slab and lateral bin;
    ``first_m`` and ``last_m`` [A, SLABS, 3] the nearest and farthest occupied one (±inf where none)."""

    counts: np.ndarray
    start_m: float
    step_m: float
    first_m: np.ndarray
    last_m: np.ndarray

    @property
    def samples(self) -> int:
        return self.counts.shape[-1] - 1

    def colliding_cells(self, azimuth: np.ndarray, shift_m: np.ndarray, owner: np.ndarray, cell: np.ndarray,
                        lo_m: np.ndarray, hi_m: np.ndarray, owners: int) -> np.ndarray:
        """For bodies standing along directions ``azimuth`` [Q] (indices into ``counts``) moved out by ``shift_m``
        [Q], how many of each owner's cells hold an occupied sample: the parts [P] of ``owners`` bodies, each its
        owner's, cell (slab·3 + lateral bin) and extent [lo, hi] along the direction (metres); → [Q, owners]."""
        q = len(azimuth)
        azimuth = np.asarray(azimuth)
        cells = SLABS * 3
        first_all = self.first_m.reshape(-1, cells)[azimuth]  # [Q, cells]
        used = np.isfinite(first_all).any(axis=0)[cell]  # parts in cells no direction here has anything in
        owner, cell, lo_m, hi_m = owner[used], cell[used], lo_m[used], hi_m[used]
        lo = lo_m[None] + shift_m[:, None]  # [Q, P]
        hi = hi_m[None] + shift_m[:, None]
        rows, parts = np.nonzero((hi >= first_all[:, cell]) & (lo <= self.last_m.reshape(-1, cells)[azimuth][:, cell]))
        n = self.samples
        a = azimuth[rows] * cells + cell[parts]
        i0 = np.clip(np.ceil((lo[rows, parts] - self.start_m) / self.step_m), 0, n).astype(np.intp)
        i1 = np.clip(np.floor((hi[rows, parts] - self.start_m) / self.step_m) + 1, 0, n).astype(np.intp)
        flat = self.counts.reshape(-1, n + 1)
        hit = (i1 > i0) & (flat[a, np.maximum(i1, i0)] > flat[a, i0])
        out = np.bincount(rows[hit] * owners + owner[parts[hit]], minlength=q * owners)
        return out.reshape(q, owners)


def occupancy(scene: ObstacleScene, centre: np.ndarray, horizontals: np.ndarray, body_height_m: float, hand: str,
              start_m: float = -0.4, stop_m: float = 1.6, step_m: float = 0.04) -> Occupancy:
    """The receptacle's occupancy along unit floor directions ``horizontals`` [A, 3] from ``centre``'s vertical axis,
    in the envelope's cells for a body of ``body_height_m`` reaching with ``hand`` (a left arm mirrors the lateral
    bins)."""
    r = np.arange(start_m, stop_m + 1e-9, step_m)
    u = np.asarray(horizontals, dtype=np.float64)[:, :2]
    side = np.stack([-u[:, 1], u[:, 0]], 1)  # z × u
    mirror = 1.0 if hand == "right" else -1.0
    lat = mirror * np.asarray(LATERAL_LINES) * body_height_m
    xy = (np.asarray(centre, dtype=np.float64)[None, None, None, :2] + r[None, None, :, None] * u[:, None, None]
          + lat[None, :, None, None] * side[:, None, None])  # [A, L, R, 2]
    top = SLABS * SLAB * body_height_m
    pts = xy.reshape(-1, 2)
    n = len(pts)
    up_o = np.column_stack([pts, np.full(n, -BELOW_FLOOR_M)])
    down_o = np.column_stack([pts, np.full(n, top)])
    t = scene.caster.first_hit(np.vstack([up_o, down_o]),
                               np.vstack([np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([0.0, 0.0, -1.0], (n, 1))]))
    bottom = -BELOW_FLOOR_M + t[:n]
    upper = np.where(np.isfinite(t[n:]), top - t[n:], top)
    hit = bottom <= top
    edges = np.arange(SLABS + 1) * SLAB * body_height_m
    slab_occ = hit[:, None] & (bottom[:, None] < edges[None, 1:]) & (upper[:, None] > edges[None, :-1])  # [n, S]
    slab_occ = slab_occ.reshape(len(u), len(lat), len(r), SLABS)
    occ = np.zeros((len(u), SLABS, 3, len(r)), dtype=bool)
    for line, bins in enumerate(line_bins()):
        for b in bins:
            occ[:, :, b] |= slab_occ[:, line].transpose(0, 2, 1)
    counts = np.concatenate([np.zeros((*occ.shape[:3], 1), np.int32), np.cumsum(occ, axis=-1, dtype=np.int32)], -1)
    anywhere = occ.any(axis=-1)
    first = np.where(anywhere, r[np.argmax(occ, axis=-1)], np.inf)
    last = np.where(anywhere, r[len(r) - 1 - np.argmax(occ[..., ::-1], axis=-1)], -np.inf)
    return Occupancy(counts=counts, start_m=start_m, step_m=step_m, first_m=first, last_m=last)
