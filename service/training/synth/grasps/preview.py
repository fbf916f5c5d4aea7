"""A preview sheet of a grasp split: random grasps, one family after another, each on its posed object."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import trimesh

from service.core.vectors import unit
from service.training.synth.grasps.dataset import load_grasps, object_mesh
from service.training.synth.grasps.hand_kit import HAND_ASSET


def render_preview(directory: str | Path, split: str, path: str | Path, n: int = 12, seed: int = 0,
                   size: int = 220) -> Path:
    """A grid PNG of ``n`` random grasps of a split (as many families as possible), each hand on its posed object
    from two views at right angles, each about 20° off the plane perpendicular to the approach direction (so the
    contact between hand and object is in sight)."""
    from service.core.bodies.registry import BodyModels
    from service.core.render import PALETTE, MeshItem, encode_png, render_views, tile_grid

    g, manifest = load_grasps(directory, split)
    hand = BodyModels().get(HAND_ASSET)
    rng = np.random.Generator(np.random.PCG64(seed))
    fam = np.array([manifest["objects"][i]["family"] for i in g["object_index"]])
    order = rng.permutation(len(fam))
    picks, seen = [], set()
    for i in order:  # one per family first, then the rest
        if fam[i] not in seen:
            picks.append(int(i))
            seen.add(fam[i])
    picks += [int(i) for i in order if int(i) not in picks]
    picks = picks[:n]
    meshes: dict[int, trimesh.Trimesh] = {}
    tiles = []
    for i in picks:
        oi = int(g["object_index"][i])
        if oi not in meshes:
            meshes[oi] = object_mesh(manifest, oi)
        mesh = meshes[oi]
        r, t = g["object_rotation"][i], g["object_translation"][i]
        with torch.no_grad():
            v = hand(global_orient=torch.as_tensor(g["global_orient"][i:i + 1]),
                     hand_pose=torch.as_tensor(g["hand_pose"][i:i + 1]),
                     transl=torch.as_tensor(g["transl"][i:i + 1])).vertices[0].double().numpy()
        u = g["approach_direction"][i].astype(np.float64)
        side = unit(np.cross(u, [0.0, 0.0, 1.0]) if abs(u[2]) < 0.95 else np.cross(u, [1.0, 0.0, 0.0]))
        views = [unit(side + 0.35 * u), unit(np.cross(u, side) + 0.35 * u)]
        views = [(w[0], w[2], -w[1]) for w in views]  # render_views(up="z") takes y-up view vectors
        items = [MeshItem(np.asarray(mesh.vertices) @ r.T + t, np.asarray(mesh.faces), PALETTE["object"]),
                 MeshItem(v, hand.faces, PALETTE["hand"])]
        tiles.append(render_views(items, views=views, size=size, up="z"))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(encode_png(tile_grid(tiles, 3)))
    return out
