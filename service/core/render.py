"""Headless preview rendering: meshes to a shaded PNG from a few fixed views, on the CPU.

No GPU, no display, no OpenGL and no system packages: a z-buffer rasteriser compiled with numba
(:mod:`~service.core.raster`) finds the nearest triangle at each pixel and its barycentric coordinates; the rest is
numpy. Shading is two-sided Lambert with a head light plus a key light, using vertex normals
interpolated across each triangle, so bodies look smooth at a few hundred pixels.

Views are orthographic and share one scale and centre, so the sizes in one picture compare. ``up`` names the world's
up axis: ``"y"`` for the SMPL-X/MANO canonical frame (facing +z), ``"z"`` for the service's world frame (facing −y is
"front" there, as for an avatar that stands at the origin looking along −y; use ``views`` to pick others).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

# Camera directions (from the scene towards the camera) in a y-up frame; z-up frames are mapped to these.
_VIEW_DIRS_YUP = {
    "front": (0.0, 0.0, 1.0),
    "back": (0.0, 0.0, -1.0),
    "left": (1.0, 0.0, 0.0),  # the camera stands on the body's left (+x) side
    "right": (-1.0, 0.0, 0.0),
    "top": (0.0, 1.0, 0.0),
    "front_left": (0.6, 0.35, 0.72),
    "front_right": (-0.6, 0.35, 0.72),
}
DEFAULT_VIEWS = ("front", "left", "front_right")

PALETTE = {
    "body": (0.80, 0.68, 0.58),
    "hand": (0.85, 0.55, 0.45),
    "object": (0.35, 0.55, 0.85),
    "receptacle": (0.65, 0.65, 0.62),
    "floor": (0.85, 0.85, 0.85),
    "marker": (0.9, 0.15, 0.15),
}


@dataclass
class MeshItem:
    """One mesh to draw: vertices [V,3], triangles [F,3] and an RGB colour in [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[float, float, float] = PALETTE["body"]


# a mesh as the renderer takes it: a MeshItem, anything with vertices and faces (a trimesh), or (v, f[, colour])
MeshLike = MeshItem | trimesh.Trimesh | tuple


def _as_items(meshes: Sequence[MeshLike]) -> list[MeshItem]:
    items = []
    for m in meshes:
        if isinstance(m, MeshItem):
            items.append(m)
        elif hasattr(m, "vertices") and hasattr(m, "faces"):  # trimesh.Trimesh and the like
            items.append(MeshItem(np.asarray(m.vertices), np.asarray(m.faces)))
        else:
            v, f, *rest = m
            items.append(MeshItem(np.asarray(v), np.asarray(f), tuple(rest[0]) if rest else PALETTE["body"]))
    for it in items:
        it.vertices = np.asarray(it.vertices, dtype=np.float64).reshape(-1, 3)
        it.faces = np.asarray(it.faces, dtype=np.int64).reshape(-1, 3)
        if it.faces.size and (it.faces.min() < 0 or it.faces.max() >= len(it.vertices)):
            raise ValueError("face index out of range")
        if not np.all(np.isfinite(it.vertices)):
            raise ValueError("non-finite vertex")
    return items


def _camera_basis(view: str | Sequence[float], up: str) -> np.ndarray:
    """Rows: image right, image up, towards the camera (all in world coordinates)."""
    d = np.asarray(_VIEW_DIRS_YUP[view] if isinstance(view, str) else view, dtype=np.float64)
    world_up = np.array([0.0, 1.0, 0.0])
    if up == "z":  # y-up (x, y, z) -> z-up (x, -z, y): "front" looks along -y at a body facing -y
        d = np.array([d[0], -d[2], d[1]])
        world_up = np.array([0.0, 0.0, 1.0])
    elif up != "y":
        raise ValueError(f"up must be 'y' or 'z', got {up!r}")
    back = d / np.linalg.norm(d)
    ref = world_up if abs(back @ world_up) < 0.99 else np.array([0.0, 0.0, -1.0]) if up == "y" else np.array(
        [0.0, 1.0, 0.0])
    right = np.cross(ref, back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    return np.stack([right, cam_up, back])


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    n = np.linalg.norm(vn, axis=1, keepdims=True)
    return vn / np.maximum(n, 1e-12)


def render_views(
    meshes: Sequence,
    views: Sequence[str | Sequence[float]] = DEFAULT_VIEWS,
    size: int = 320,
    up: str = "y",
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    margin: float = 0.06,
) -> np.ndarray:
    """Render meshes from each view; returns one uint8 RGB image [size, size*len(views), 3] (views side by side).

    ``meshes``: MeshItem, objects with ``.vertices``/``.faces`` (trimesh) or tuples (vertices, faces[, rgb])."""
    from service.core.raster import rasterise  # (numba, on the first render only)

    items = [it for it in _as_items(meshes) if len(it.faces)]
    if not items:
        raise ValueError("nothing to render")
    allv = np.concatenate([it.vertices[np.unique(it.faces)] for it in items])  # only the drawn vertices
    centre = 0.5 * (allv.min(0) + allv.max(0))
    radius = float(np.max(np.linalg.norm(allv - centre, axis=1))) or 1.0
    scale = size * (1 - 2 * margin) / (2 * radius)  # pixels per metre, the same in every view

    v = np.concatenate([it.vertices for it in items])
    offsets = np.cumsum([0] + [len(it.vertices) for it in items])[:-1]
    f = np.concatenate([it.faces + o for it, o in zip(items, offsets, strict=True)])
    face_color = np.concatenate([np.tile(np.asarray(it.color, float), (len(it.faces), 1)) for it in items])
    vn = np.concatenate([_vertex_normals(it.vertices, it.faces) for it in items])

    tiles = []
    for view in views:
        basis = _camera_basis(view, up)
        q = (v - centre) @ basis.T  # camera coordinates: right, up, towards camera
        p = np.stack([size / 2 + q[:, 0] * scale, size / 2 - q[:, 1] * scale, q[:, 2]], 1)
        face_id, bary = rasterise(p, f, size, size)
        img = np.tile(np.asarray(background, float), (size * size, 1))
        hit = face_id >= 0
        fid = face_id[hit]
        n = (bary[hit, :, None] * vn[f[fid]]).sum(1) @ basis.T
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        # two-sided: flip normals that face away from the camera
        n *= np.where(n[:, 2:3] < 0, -1.0, 1.0)
        key = np.array([-0.45, 0.6, 0.66])
        key /= np.linalg.norm(key)
        light = 0.25 + 0.45 * n[:, 2] + 0.35 * np.clip(n @ key, 0.0, None)
        img[hit] = np.clip(face_color[fid] * light[:, None], 0.0, 1.0)
        tiles.append((img.reshape(size, size, 3) * 255 + 0.5).astype(np.uint8))
    return np.concatenate(tiles, axis=1)


def scene_items(*, body: MeshLike | None = None, hands: Sequence[MeshLike] = (), object: MeshLike | None = None,
                receptacle: MeshLike | None = None, others: Sequence[MeshLike] = ()) -> list[MeshItem]:
    """MeshItems in the standard colours for a grasp scene; each argument is (vertices, faces) or a trimesh."""
    items = []
    for mesh, colour in ((receptacle, "receptacle"), (object, "object"), (body, "body")):
        if mesh is not None:
            it = _as_items([mesh])[0]
            items.append(MeshItem(it.vertices, it.faces, PALETTE[colour]))
    for mesh in hands:
        it = _as_items([mesh])[0]
        items.append(MeshItem(it.vertices, it.faces, PALETTE["hand"]))
    items.extend(_as_items(list(others)))
    return items


def tile_grid(tiles: Sequence[np.ndarray], cols: int) -> np.ndarray:
    """Equal-sized RGB tiles [H, W, 3] in rows of ``cols``, the last row padded with white."""
    tiles = list(tiles)
    while len(tiles) % cols:
        tiles.append(np.full_like(tiles[0], 255))
    return np.concatenate([np.concatenate(tiles[k:k + cols], 1) for k in range(0, len(tiles), cols)], 0)


def encode_png(rgb: np.ndarray) -> bytes:
    """Encode an uint8 RGB image [H,W,3] as PNG bytes (zlib, no filtering; deterministic)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError("expected an [H, W, 3] image")
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def decode_png(data: bytes) -> np.ndarray:
    """Decode the PNGs :func:`encode_png` writes (8-bit RGB, filter 0) back to an array; for tests."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    pos, idat, w, h = 8, b"", 0, 0
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        tag = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        if tag == b"IHDR":
            w, h = struct.unpack(">II", body[:8])
        elif tag == b"IDAT":
            idat += body
        pos += 12 + length
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + 3 * w)
    if np.any(raw[:, 0] != 0):
        raise ValueError("only filter type 0 is supported")
    return raw[:, 1:].reshape(h, w, 3).copy()


def render_png(meshes: Sequence, path: str | Path | None = None, **kwargs: Any) -> bytes:
    """Render (see :func:`render_views`) and return PNG bytes; also write them to ``path`` when given."""
    data = encode_png(render_views(meshes, **kwargs))
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(data)
    return data
