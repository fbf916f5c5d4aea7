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

from service.core.render import PALETTE, MeshItem, render_png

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


def scene_png(parts: Sequence[tuple[str, trimesh.Trimesh]], *, size: int = 320,
              views: Sequence[str] = PREVIEW_VIEWS) -> bytes:
    """A PNG preview of the parts from a few views, side by side, in the renderer's standard colours."""
    items = [MeshItem(np.asarray(m.vertices), np.asarray(m.faces), _colour(name)) for name, m in parts]
    return render_png(items, up="z", views=views, size=size)
