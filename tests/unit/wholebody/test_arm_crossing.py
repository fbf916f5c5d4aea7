"""Arms through the furniture: a T-posed body's arm through a thin panel is found, the other arm and a body away
from the panel are clear, and the grid spares the exact test far from it."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from service.core.geometry.sdf import MeshSDF
from service.core.wholebody.arm_crossing import ARM_BONES, arms_through, bone_points
from tests.unit.wholebody.test_wholebody import BODY, standing


def _joints(bundle, params: dict) -> np.ndarray:
    with torch.no_grad():
        return bundle.bodies.get(BODY)(**{k: torch.as_tensor(v, dtype=torch.float32)
                                          for k, v in params.items()}).joints.double().numpy()


def _panel_across_left_forearm(bundle) -> tuple[np.ndarray, np.ndarray]:
    """A 2 cm panel (x thickness) standing across the rest body's left forearm, halfway from elbow to wrist."""
    j = _joints(bundle, standing(bundle))[0]
    _, elbow, wrist, _ = ARM_BONES["left"]
    x = 0.5 * (j[elbow, 0] + j[wrist, 0])
    panel = trimesh.creation.box((0.02, 0.6, 1.0))
    panel.apply_translation((x, j[wrist, 1], j[wrist, 2]))
    return panel.vertices, panel.faces


def test_an_arm_through_a_thin_panel_is_found(bundle):
    inside = MeshSDF(*_panel_across_left_forearm(bundle)).contains
    joints = _joints(bundle, standing(bundle))
    assert arms_through(joints, "left", inside).tolist() == [True]
    assert arms_through(joints, "right", inside).tolist() == [False]
    moved = standing(bundle)
    moved["transl"][:, 1] += 1.0  # a metre behind the panel
    assert arms_through(_joints(bundle, moved), "left", inside).tolist() == [False]


def test_the_grid_decides_the_points_away_from_the_surface(bundle):
    sdf = MeshSDF(*_panel_across_left_forearm(bundle))
    far = standing(bundle)
    far["transl"][:, 1] += 1.0
    asked: list[int] = []

    def inside(points: np.ndarray) -> np.ndarray:
        asked.append(len(points))
        return sdf.contains(points)

    assert arms_through(_joints(bundle, far), "left", inside, sdf.signed_distance).tolist() == [False]
    assert asked == []  # a metre away: the grid alone clears the arm
    near = _joints(bundle, standing(bundle))
    assert arms_through(near, "left", inside, sdf.signed_distance).tolist() == [True]
    assert 0 < asked[0] < len(bone_points(near, "left")[0])  # only the points near the panel tested exactly

    def thick(points: np.ndarray) -> np.ndarray:  # a slab 20 cm thick around the panel: the grid alone says inside
        return np.abs(points[:, 0] - float(near[0, ARM_BONES["left"][1:3], 0].mean())) - 0.10

    def never_inside(points: np.ndarray) -> np.ndarray:
        return np.zeros(len(points), dtype=bool)

    assert arms_through(near, "left", never_inside, thick).tolist() == [True]  # the grid's deep points decide
