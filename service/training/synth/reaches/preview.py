"""A preview sheet of reach records: rows by height band, each body with its target and arm direction."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.training.synth.reaches.config import GENDERS, HEIGHT_BANDS, height_band
from service.training.synth.reaches.kit import body_kit
from service.training.synth.reaches.posing import pose_smplx


def render_preview(rec: dict[str, np.ndarray], path: Path, per_band: int = 6, seed: int = 0,
                   views: tuple[str, ...] = ("right", "front_right"), size: int = 220) -> Path:
    """A PNG sheet: one row per height band, ``per_band`` random records each, from ``views``, all at one scale
    (a 1.6 m floor square and a 2.1 m mast fix the framing). The target is a red cube, the arm direction a red
    stick from it."""
    from service.core.render import PALETTE, MeshItem, encode_png, render_views

    rng = np.random.default_rng(seed)
    bands = height_band(rec["height"])
    floor_v = np.array([[-0.6, -0.002, -0.9], [0.6, -0.002, -0.9], [0.6, -0.002, 0.3], [-0.6, -0.002, 0.3]])
    floor = MeshItem(floor_v, np.array([[0, 2, 1], [0, 3, 2]]), PALETTE["floor"])
    mast = MeshItem(np.array([[0, 2.1, -0.3], [0.001, 2.1, -0.3], [0, 2.101, -0.3]]), np.array([[0, 1, 2]]),
                    (1.0, 1.0, 1.0))
    cube_v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    cube_f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                       [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    rows = []
    for bi in range(len(HEIGHT_BANDS)):
        ids = np.nonzero(bands == bi)[0]
        pick = rng.choice(ids, size=min(per_band, len(ids)), replace=False) if len(ids) else []
        tiles = []
        for i in pick:
            g = GENDERS[int(rec["gender"][i])]
            verts, _ = pose_smplx(g, rec["fullpose"][i:i + 1], rec["transl"][i:i + 1], rec["betas"][i:i + 1])
            w = rec["wrist"][i].astype(float)
            d = rec["direction"][i].astype(float)
            stick = w + np.outer(np.linspace(0, 0.35, 8), d)
            items = [floor, mast, MeshItem(verts[0], body_kit(g).faces, PALETTE["body"]),
                     MeshItem(cube_v * 0.025 + w, cube_f, PALETTE["marker"])]
            items += [MeshItem(cube_v * 0.008 + p, cube_f, PALETTE["marker"]) for p in stick[1:]]
            tiles.append(render_views(items, views=views, size=size))
        blank = np.full((size, size * len(views), 3), 255, np.uint8)
        tiles += [blank] * (per_band - len(tiles))
        row = np.concatenate(tiles, axis=1)
        row[:, :: size * len(views)] = 120  # tile separators
        rows.append(row)
        rows.append(np.full((3, row.shape[1], 3), 60, np.uint8))
    img = np.concatenate(rows[:-1], axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_png(img))
    return path
