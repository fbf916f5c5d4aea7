"""Scene files of a grasp result: one binary glTF (GLB) of named parts and a PNG preview from the project renderer.

The parts are world-frame meshes (z-up, metres). glTF is y-up by specification, so every node carries the rotation
from the service's z-up world to glTF's y-up frame; the mesh data itself stays in world coordinates, and a reader
that ignores node transforms gets the request's frame back.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np
import trimesh

from service.core.render import PALETTE, MeshItem, encode_png, render_views

# (x, y, z) world, z-up → (x, z, -y) glTF, y-up.
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0, 0.0],
                         [0.0, 0.0, 1.0, 0.0],
                         [0.0, -1.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])

PART_COLOURS = {"body": PALETTE["body"], "hand": PALETTE["hand"], "guide_hand": PALETTE["hand"],
                "object": PALETTE["object"], "receptacle": PALETTE["receptacle"]}
PREVIEW_VIEWS = ("front", "left", "front_right")


def _colour(name: str) -> tuple[float, float, float]:
    for key, colour in PART_COLOURS.items():
        if name == key or name.startswith(key):
            return colour
    return PALETTE["receptacle"]


def scene_glb(parts: Sequence[tuple[str, trimesh.Trimesh]], *, y_up: bool = True) -> bytes:
    """GLB bytes with one named node and mesh per part (coloured as in the previews)."""
    scene = trimesh.Scene()
    transform = Z_UP_TO_Y_UP if y_up else np.eye(4)
    for name, mesh in parts:
        m = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
        rgba = np.array([*(int(255 * c + 0.5) for c in _colour(name)), 255], dtype=np.uint8)
        m.visual = trimesh.visual.ColorVisuals(m, face_colors=np.tile(rgba, (len(m.faces), 1)))
        scene.add_geometry(m, node_name=name, geom_name=name, transform=transform)
    return scene.export(file_type="glb")


def load_glb_parts(data: bytes) -> dict[str, trimesh.Trimesh]:
    """Parts of a GLB written by :func:`scene_glb`, by name, in the world frame (node transforms ignored)."""
    scene = trimesh.load(io.BytesIO(data), file_type="glb")
    return {name: g for name, g in scene.geometry.items()}


def approach_views(approach_direction: Sequence[float]) -> list[tuple[float, float, float]]:
    """Camera directions (renderer convention, y-up vectors) that see both the person and into the receptacle:
    three-quarter views from either side of the approach, from above, and one from the front and high up."""
    a = np.asarray(approach_direction, dtype=np.float64)
    h = np.array([a[0], a[1], 0.0])
    h = h / np.linalg.norm(h) if np.linalg.norm(h) > 1e-6 else np.array([0.0, -1.0, 0.0])
    side = np.array([-h[1], h[0], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    world = [0.6 * h + 0.8 * side + 0.5 * up, 0.6 * h - 0.8 * side + 0.5 * up, 0.5 * h + 0.9 * up]
    return [(float(w[0]), float(w[2]), float(-w[1])) for w in world]  # z-up world → the renderer's y-up frame


def scene_png(parts: Sequence[tuple[str, trimesh.Trimesh]], *, size: int = 320,
              views: Sequence = PREVIEW_VIEWS, approach_direction: Sequence[float] | None = None,
              close_up_m: float | None = 0.15) -> bytes:
    """A PNG preview of the parts from a few views, side by side, in the renderer's standard colours.

    With ``approach_direction`` the views follow the grasp (see :func:`approach_views`); with ``close_up_m`` two last
    tiles show, enlarged, only the object and what of the person lies within that distance of its centre (the
    receptacle left out, so it hides nothing), from either side of the approach, so the fingers can be seen."""
    items = [MeshItem(np.asarray(m.vertices), np.asarray(m.faces), _colour(name)) for name, m in parts]
    views = list(approach_views(approach_direction) if approach_direction is not None else views)
    tiles = [render_views(items, views=views, up="z", size=size)]
    obj = dict(parts).get("object")
    if close_up_m and obj is not None:
        lo, hi = np.asarray(obj.vertices).min(0), np.asarray(obj.vertices).max(0)
        centre = 0.5 * (lo + hi)
        near = []
        for (name, _), it in zip(parts, items, strict=True):
            if name == "receptacle":
                continue
            keep = np.all(np.linalg.norm(it.vertices[it.faces] - centre, axis=2) < close_up_m, axis=1)
            if keep.any():
                near.append(MeshItem(it.vertices, it.faces[keep], it.color))
        if near:
            tiles.append(render_views(near, views=views[:2], up="z", size=size))
    return encode_png(np.concatenate(tiles, axis=1))
