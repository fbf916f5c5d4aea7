"""The palm of a MANO hand: its direction, from an annotated vertex pair, and its palmar-side vertices.

The palm direction (DESIGN §3) points out of the palm towards what the hand holds: unit(v[b] − v[a]) for the
asset's pair (a, b) — the stand-in's from its annotations, CGrasp's (216, 220) on the licensed mesh.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh

# CGrasp's hand-direction vertex pair on the licensed MANO mesh: d = unit(v[220] − v[216]) (research notes §3.1)
OFFICIAL_PALM_PAIR = (216, 220)
THUMB_JOINTS = (13, 14, 15)  # MANO joints of the thumb


def palm_direction(vertices: torch.Tensor | np.ndarray, pair: tuple[int, int]) -> torch.Tensor | np.ndarray:
    """Unit palm directions of hands [..., V, 3] (torch or numpy, the same type back) → [..., 3]."""
    a, b = pair
    d = vertices[..., b, :] - vertices[..., a, :]
    if isinstance(d, torch.Tensor):
        return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)


def palmar_vertices(rest_vertices: np.ndarray, faces: np.ndarray, rest_joints: np.ndarray, lbs_weights: np.ndarray,
                    pair: tuple[int, int]) -> np.ndarray:
    """Palmar-side vertices of a rest right hand [V] (bool): normals towards the palm direction; on the thumb,
    normals towards the palm's centre; none on the back of the wrist (where grasps should not touch)."""
    palm_n = palm_direction(rest_vertices, pair)
    normals = np.asarray(trimesh.Trimesh(rest_vertices, faces, process=False).vertex_normals)
    link = lbs_weights.argmax(1)
    inner = normals @ palm_n > 0.35
    centre = rest_joints[[0, 1, 4, 7, 10]].mean(0) + 0.03 * palm_n
    thumb = np.isin(link, THUMB_JOINTS)
    to_c = centre - rest_vertices
    to_c /= np.maximum(np.linalg.norm(to_c, axis=1, keepdims=True), 1e-12)
    inner[thumb] = (normals[thumb] * to_c[thumb]).sum(1) > 0.2
    far_from_wrist = np.linalg.norm(rest_vertices - rest_joints[0], axis=1) > 0.035
    return inner & (far_from_wrist | (link != 0))
