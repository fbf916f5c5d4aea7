"""DESIGN §7 metrics on constructed cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from service.core import metrics
from service.core.bodies.palm import palm_direction
from service.core.geometry.sdf import MeshSDF

BOX_HALF = np.array([0.05, 0.05, 0.05])


@pytest.fixture(scope="module")
def box_sdf() -> MeshSDF:
    box = trimesh.creation.box(2 * BOX_HALF)
    return MeshSDF(box.vertices, box.faces)


def hand_cube(z_lo: float, n: int = 11, size: float = 0.02) -> np.ndarray:
    """A cube of points: x, y in [-size/2, size/2], z from z_lo to z_lo + size, n per side."""
    xs = np.linspace(-size / 2, size / 2, n)
    zs = np.linspace(z_lo, z_lo + size, n)
    return np.stack(np.meshgrid(xs, xs, zs, indexing="ij"), -1).reshape(-1, 3)


def test_cube_of_points_half_inside_a_box(box_sdf):
    # z layers 0.0405 ... 0.0605 (2 mm apart); the box top is at z = 0.05
    pts = hand_cube(0.0405)
    sd = box_sdf.signed_distance(pts)
    z = pts[:, 2]
    np.testing.assert_allclose(sd[z > 0.05], z[z > 0.05] - 0.05, atol=1e-12)
    assert metrics.contact_ratio(sd) == pytest.approx(np.mean(z <= 0.051))  # layers up to 0.0505 → 6/11
    assert metrics.contact_ratio(sd) == pytest.approx(6 / 11)
    assert metrics.penetration_percentage(sd) == pytest.approx(100 * 5 / 11)  # 0.0405..0.0485 are ≥ 1 mm deep
    assert metrics.max_penetration_depth_mm(sd) == pytest.approx(9.5)
    res = metrics.penetration_depth_along(pts, [0, 0, 1], box_sdf)
    assert res.converged and res.depth_mm == pytest.approx(9.5, abs=0.02)
    # along an oblique approach the hand has to travel 9.5 mm / cos(45°)
    oblique = metrics.penetration_depth_mm(pts, [1, 0, 1], box_sdf)
    assert oblique == pytest.approx(9.5 * math.sqrt(2), abs=0.05)
    assert metrics.penetration_exit_depth_mm(pts, [1, 0, 1], box_sdf) == pytest.approx(oblique, abs=0.05)


def test_points_outside_have_no_penetration(box_sdf):
    pts = hand_cube(0.06)
    sd = box_sdf.signed_distance(pts)
    assert metrics.penetration_percentage(sd) == 0.0 and metrics.max_penetration_depth_mm(sd) == 0.0
    assert metrics.contact_ratio(sd) == 0.0
    assert metrics.penetration_depth_mm(pts, [0, 0, 1], box_sdf) == 0.0


def test_depth_clears_concave_objects_without_reentering():
    # A U-shaped object: the hand's points sit in the left arm; leaving sideways (+x) they would cross the gap and
    # enter the right arm, so the clearing translation must carry them past the right arm too.
    left = trimesh.creation.box((0.02, 0.04, 0.04))
    left.apply_translation([-0.03, 0, 0])
    right = left.copy()
    right.apply_translation([0.06, 0, 0])
    base = trimesh.creation.box((0.08, 0.04, 0.01))
    base.apply_translation([0, 0, -0.025])
    u = trimesh.util.concatenate([left, right, base])
    sdf = MeshSDF(u.vertices, u.faces)
    pts = np.array([[-0.035, 0.0, 0.0], [-0.025, 0.0, 0.0], [0.010, 0.0, 0.0]])  # third one starts in the gap
    # the first vertex exits the left arm after 15 mm; by then the third is inside the right arm (from 10 mm) and
    # leaves it only after 30 mm
    res = metrics.penetration_depth_along(pts, [1, 0, 0], sdf)
    assert res.converged and res.depth_mm == pytest.approx(30.0, abs=0.05)
    # the lenient reading: only the two vertices inside at the start, each until it is out (15 mm for the first)
    assert metrics.penetration_exit_depth_mm(pts, [1, 0, 0], sdf) == pytest.approx(15.0, abs=0.05)
    assert metrics.penetration_exit_depth_mm(pts + np.array([0.0, 0.0, 0.1]), [1, 0, 0], sdf) == 0.0


def test_penetration_volume_of_overlapping_boxes():
    a = trimesh.creation.box((0.04, 0.04, 0.04))
    b = trimesh.creation.box((0.04, 0.04, 0.04))
    b.apply_translation([0.02, 0.0, 0.0])
    vol = metrics.penetration_volume_cm3(a.vertices, a.faces, b.vertices, b.faces)
    assert vol == pytest.approx(2 * 4 * 4, rel=1e-9)  # 32 cm³: exactly 20 x 40 x 40 voxels
    far = b.copy()
    far.apply_translation([0.1, 0, 0])
    assert metrics.penetration_volume_cm3(a.vertices, a.faces, far.vertices, far.faces) == 0.0


def test_penetration_volume_of_a_sphere_inside_a_box():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.01)
    sphere.apply_translation([0.003, -0.002, 0.0011])  # off the voxel grid
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    vol = metrics.penetration_volume_cm3(sphere.vertices, sphere.faces, box.vertices, box.faces)
    assert vol == pytest.approx(sphere.volume * 1e6, rel=0.02)  # ≈ 4.19 cm³ up to voxel noise


def test_pose_diversity_ignores_rigid_placement():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(50, 3)) * 0.05
    rots = [trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3] for _ in range(4)]
    wrists = rng.normal(size=(4, 3))
    same = np.stack([base @ r.T + w for r, w in zip(rots, wrists, strict=True)])
    assert metrics.pose_diversity_cm(same, wrists, np.stack(rots)) == pytest.approx(0.0, abs=1e-9)
    # two poses differing by a 1 cm shift of every vertex in the canonical frame → 1 cm
    dx = np.array([0.01, 0.0, 0.0])
    other = (base + dx) @ rots[1].T + wrists[1]
    pair = np.stack([same[0], other])
    assert metrics.pose_diversity_cm(pair, wrists[:2], np.stack(rots[:2])) == pytest.approx(1.0)
    # three poses shifted by 0, 1, 2 cm → mean of (1, 2, 1) = 4/3
    three = np.stack([base, base + dx, base + 2 * dx])
    assert metrics.pose_diversity_cm(three, np.zeros((3, 3)), np.stack([np.eye(3)] * 3)) == pytest.approx(4 / 3)
    assert metrics.pose_diversity_cm(three[:1], np.zeros((1, 3)), np.eye(3)[None]) == 0.0


def test_direction_and_wrist_errors():
    assert metrics.direction_error_deg([0, 0, 1], [0, 0, 2]) == pytest.approx(0.0)
    assert metrics.direction_error_deg([0, 0, 1], [1, 0, 0]) == pytest.approx(90.0)
    assert metrics.direction_error_deg([0, 0, 1], [0, 0, -1]) == pytest.approx(180.0)
    batch = metrics.direction_error_deg(np.array([[1, 0, 0], [1, 0, 0]]), np.array([[1, 1, 0], [1e-7, 1, 0]]))
    np.testing.assert_allclose(batch, [45.0, 90.0], atol=1e-4)
    small = metrics.direction_error_deg([1, 0, 0], [1, 1e-6, 0])  # stable for tiny angles
    assert small == pytest.approx(math.degrees(1e-6), rel=1e-6)
    with pytest.raises(ValueError):
        metrics.direction_error_deg([0, 0, 0], [1, 0, 0])
    assert metrics.wrist_error_cm([0, 0, 1], [0, 0.03, 1.04]) == pytest.approx(5.0)
    np.testing.assert_allclose(metrics.wrist_error_cm(np.zeros((2, 3)), [[0.01, 0, 0], [0, 0.02, 0]]), [1.0, 2.0])


def test_torch_inputs_and_helpers():
    sd = torch.tensor([-0.002, 0.0005, 0.01])
    assert metrics.contact_ratio(sd) == pytest.approx(2 / 3)
    assert metrics.penetration_percentage(sd) == pytest.approx(100 / 3)
    v = np.zeros((2, 5, 3))
    v[:, 4] = [0, 2, 0]
    np.testing.assert_allclose(palm_direction(v, (0, 4)), [[0, 1, 0], [0, 1, 0]])
    s = metrics.summarize([1.0, 2.0, 3.0, 4.0])
    assert s["mean"] == 2.5 and s["median"] == 2.5 and s["n"] == 4 and s["p90"] == pytest.approx(3.7)


def test_hand_object_metrics_bundle(box_sdf):
    hand = trimesh.creation.box((0.02, 0.02, 0.02))
    hand.apply_translation([0.0, 0.0, 0.055])  # lower half (5 mm) inside the box
    m = metrics.hand_object_metrics(hand.vertices, [0, 0, 1], box_sdf, hand_faces=hand.faces, with_volume=True)
    assert m.max_depth_mm == pytest.approx(5.0) and m.penetration_depth_mm == pytest.approx(5.0, abs=0.02)
    assert m.penetration_volume_cm3 == pytest.approx(2 * 2 * 0.5, rel=1e-9)
    assert m.contact_ratio == pytest.approx(0.5) and m.penetration_percent == pytest.approx(50.0)
    assert m.as_dict()["sdf_method"] == box_sdf.report.method
    with pytest.raises(ValueError):
        metrics.hand_object_metrics(hand.vertices, [0, 0, 1], box_sdf, with_volume=True)


def test_palm_direction_frames_fix_the_direction_and_leave_the_roll():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(20, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[0], d[1] = [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]
    frames = metrics.palm_direction_frames(d)
    assert np.allclose(frames @ np.array([0.0, 0.0, 1.0]), d, atol=1e-12)
    assert np.allclose(np.einsum("nij,nkj->nik", frames, frames), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(frames), 1.0)
    # one hand shape placed with the same palm direction but rolled about it: the full-frame alignment sees no
    # difference, the palm-direction alignment sees the roll
    base = rng.normal(size=(40, 3)) * 0.05
    roll = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])[:3, :3]
    pair = np.stack([base, base @ roll.T])
    z = np.tile([0.0, 0.0, 1.0], (2, 1))
    assert metrics.pose_diversity_cm(pair, np.zeros((2, 3)), np.stack([np.eye(3), roll])) == pytest.approx(0, abs=1e-9)
    assert metrics.pose_diversity_cm(pair, np.zeros((2, 3)), metrics.palm_direction_frames(z)) > 1.0
