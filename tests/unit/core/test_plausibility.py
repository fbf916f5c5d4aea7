"""Plausibility of a posed body (DESIGN §7) on constructed bodies whose answers are known, and the hull margin on
2-D shapes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from service.core import plausibility as P
from service.core.rotations import axis_angle_to_matrix

BODY = "standin-smplx-neutral"


def _posed(bundle, lift: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, P.BodyRegions]:
    """The rest body turned z-up, facing −y, feet on the floor (then lifted by ``lift``): vertices, faces, joints."""
    body = bundle.bodies.get(BODY)
    with torch.no_grad():
        out = body(global_orient=torch.tensor([[np.pi / 2, 0.0, 0.0]]))
    v, j = out.vertices[0].double().numpy(), out.joints[0, :55].double().numpy()
    dz = -v[:, 2].min() + lift
    up = np.array([0.0, 0.0, dz])
    v, j = v + up, j + up
    return v, np.asarray(body.faces), j, P.body_regions(body.model.lbs_weights.detach().numpy())


def test_hull_margin_is_signed_distance_to_the_boundary():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert P.hull_margin(square, [0.5, 0.5]) == pytest.approx(0.5)
    assert P.hull_margin(square, [0.9, 0.5]) == pytest.approx(0.1)
    assert P.hull_margin(square, [2.0, 0.5]) == pytest.approx(-1.0)
    assert P.hull_margin(square, [2.0, 2.0]) == pytest.approx(-np.sqrt(2))
    assert P.hull_margin(square[:2], [0.5, 1.0]) == pytest.approx(-1.0)  # a segment has no inside
    assert P.hull_margin(np.zeros((0, 2)), [0.0, 0.0]) == -np.inf


def test_volume_centroid_of_closed_meshes():
    box = trimesh.creation.box((1.0, 2.0, 3.0)).apply_translation([1.0, -2.0, 0.5])
    np.testing.assert_allclose(P.volume_centroid(box.vertices, box.faces), [1.0, -2.0, 0.5], atol=1e-12)
    cone = trimesh.creation.cone(radius=1.0, height=4.0, sections=256)  # centroid a quarter up from the base
    np.testing.assert_allclose(P.volume_centroid(cone.vertices, cone.faces), [0.0, 0.0, 1.0], atol=1e-3)


def test_the_rest_pose_stands_balanced_on_both_legs(bundle):
    v, f, j, regions = _posed(bundle)
    m = P.plausibility(v, f, j, regions)
    assert m["balanced"] and m["balance_margin_cm"] > 3.0
    assert m["left_leg_supported"] and m["right_leg_supported"]
    assert m["trunk_lean_deg"] < 10.0
    assert 0.0 <= m["centre_of_pressure_distance_cm"] < 15.0  # the soles' pressure centre is mid-foot, not at the ankle
    assert 0.7 < m["centre_of_mass_m"][2] < 1.2  # about hip height


def test_a_whole_body_lean_past_the_toes_is_not_balanced(bundle):
    v, f, j, regions = _posed(bundle)
    # tip the straight body forward (towards −y, where it faces) by 25° about the line through its toe tips
    toe = v[v[:, 1].argmin()]
    r = axis_angle_to_matrix(torch.tensor([np.radians(-25.0), 0.0, 0.0], dtype=torch.float64)).numpy()
    v2, j2 = (v - toe) @ r.T + toe, (j - toe) @ r.T + toe
    v2[:, 2] -= v2[:, 2].min()
    m = P.plausibility(v2, f, j2, regions)
    assert not m["balanced"] and m["balance_margin_cm"] < -10.0
    upright = P.plausibility(*_posed(bundle)[:3], regions)
    assert m["centre_of_pressure_distance_cm"] > upright["centre_of_pressure_distance_cm"] + 10.0
    assert m["trunk_lean_deg"] == pytest.approx(25.0, abs=5.0)


def test_a_lifted_body_has_no_support_and_a_head_in_a_box_is_inside(bundle):
    v, f, j, regions = _posed(bundle, lift=0.05)
    m = P.plausibility(v, f, j, regions, receptacle_hull=trimesh.creation.box((0.1, 0.1, 0.1)).vertices)
    assert not m["balanced"] and m["balance_margin_cm"] is None
    sunk = P.plausibility(*_posed(bundle, lift=-0.5)[:3], regions)  # half a metre into the floor: no support either
    assert not sunk["left_leg_supported"] and not sunk["right_leg_supported"]
    assert not m["left_leg_supported"] and not m["right_leg_supported"]
    assert m["head_in_receptacle_share"] == 0.0
    head = v[regions.head]
    box = trimesh.creation.box(np.ptp(head, 0) + 0.02).apply_translation((head.min(0) + head.max(0)) / 2)
    around_head = box.vertices
    assert P.plausibility(v, f, j, regions, receptacle_hull=around_head)["head_in_receptacle_share"] == 1.0


def test_inside_a_convex_hull_agrees_with_a_delaunay_point_location_boundary_included():
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(0)
    hull_of = trimesh.creation.icosphere(2).vertices * [0.8, 0.5, 1.2] + [0.3, -0.2, 0.9]
    points = rng.uniform(hull_of.min(0) - 0.2, hull_of.max(0) + 0.2, (5000, 3))
    points[:40] = hull_of[:40]  # on the boundary
    oracle = (Delaunay(hull_of).find_simplex(points) >= 0).mean()
    assert P.inside_share(points, hull_of) == oracle
    flat = np.c_[hull_of[:, :2], np.zeros(len(hull_of))]
    assert P.inside_share(points, flat) == 0.0  # a hull without volume holds nothing
