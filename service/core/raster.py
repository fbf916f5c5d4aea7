"""The preview renderer's z-buffer: nearest-fragment rasterisation of triangles, compiled with numba.

Each triangle's pixel box is walked in turn; a pixel centre inside it (barycentric coordinates all ≥ −1e-9) takes the
fragment when it is nearer than what the pixel holds, so among fragments at the same depth the lowest face index
wins. Imported on the first render, so a process that never renders never loads numba for it.
"""

from __future__ import annotations

import math

import numba
import numpy as np

INSIDE_TOLERANCE = 1e-9  # barycentric coordinates this far below zero still cover a pixel centre (shared edges)


def rasterise(p: np.ndarray, f: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest fragment per pixel. p: [V, 3] pixel x, pixel y (down), depth (larger = nearer); f: [F, 3] triangles
    → (face id per pixel or −1 [H·W], barycentric coordinates [H·W, 3])."""
    face = np.full(width * height, -1, dtype=np.int64)
    bary = np.zeros((width * height, 3))
    if len(f):
        _rasterise(np.ascontiguousarray(p, dtype=np.float64), np.ascontiguousarray(f, dtype=np.int64), width, height,
                   np.full(width * height, -np.inf), face, bary)
    return face, bary


@numba.njit(cache=True, nogil=True)
def _rasterise(p, f, width, height, depth, face, bary) -> None:
    for t in range(f.shape[0]):
        ax, ay, az = p[f[t, 0], 0], p[f[t, 0], 1], p[f[t, 0], 2]
        bx, by, bz = p[f[t, 1], 0], p[f[t, 1], 1], p[f[t, 1], 2]
        cx, cy, cz = p[f[t, 2], 0], p[f[t, 2], 1], p[f[t, 2], 2]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        lo_x, hi_x = min(ax, bx, cx), max(ax, bx, cx)
        lo_y, hi_y = min(ay, by, cy), max(ay, by, cy)
        if abs(area) <= 1e-12 or hi_x < 0 or lo_x > width or hi_y < 0 or lo_y > height:
            continue
        x0 = min(max(math.floor(lo_x), 0), width - 1)
        x1 = min(max(math.ceil(hi_x), 0), width - 1)
        y0 = min(max(math.floor(lo_y), 0), height - 1)
        y1 = min(max(math.ceil(hi_y), 0), height - 1)
        inv = 1.0 / area
        for py in range(y0, y1 + 1):
            qy = py + 0.5
            for px in range(x0, x1 + 1):
                qx = px + 0.5
                w0 = ((bx - qx) * (cy - qy) - (by - qy) * (cx - qx)) * inv
                w1 = ((cx - qx) * (ay - qy) - (cy - qy) * (ax - qx)) * inv
                w2 = 1.0 - w0 - w1
                if w0 < -INSIDE_TOLERANCE or w1 < -INSIDE_TOLERANCE or w2 < -INSIDE_TOLERANCE:
                    continue
                d = w0 * az + w1 * bz + w2 * cz
                pix = py * width + px
                if d > depth[pix]:
                    depth[pix] = d
                    face[pix] = t
                    bary[pix, 0], bary[pix, 1], bary[pix, 2] = w0, w1, w2
