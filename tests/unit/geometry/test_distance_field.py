"""The receptacle distance field: accuracy against analytic distances, open sheets, overlapping and cracked parts,
gradients, and caching with the obstacle scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from service.core.geometry.distance_field import ReceptacleDistanceField, closed_faces, surface_points
from service.core.geometry.scene import ObstacleScene
from service.procedural import scenes

RNG = np.random.default_rng(0)


def box_sdf(points, centre, half):
    q = np.abs(points - centre) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def test_box_distances_match_the_analytic_ones():
    centre, half = np.array([0.0, 0.0, 0.5]), np.array([0.2, 0.15, 0.1])
    field = ReceptacleDistanceField(scenes.box(tuple(2 * half), tuple(centre)))
    pts = RNG.uniform(centre - half - 0.08, centre + half + 0.08, (20000, 3))
    truth = box_sdf(pts, centre, half)
    est = field.signed_distance(pts)
    band = np.abs(truth) < 0.09  # values are clamped to ±0.1 m beyond
    err = np.abs(est - truth)[band]
    # exact on faces; trilinear interpolation rounds the kinks off at edges and corners by a few millimetres
    assert np.median(err) < 1e-4 and np.percentile(err, 99) < 3e-3 and err.max() < 6e-3
    assert (np.abs(est[~band]) > 0.08).all() and (np.sign(est[~band]) == np.sign(truth[~band])).all()
    clear = np.abs(truth) > 0.012  # more than a cell from the surface the sign is never wrong
    assert ((est[clear] < 0) == (truth[clear] < 0)).all()
    assert field.report.inside_cells > 0 and field.report.open_faces == 0


def test_thin_board_and_open_sheet():
    board = ReceptacleDistanceField(scenes.box((0.6, 0.4, 0.02), (0, 0, 0.9)))
    np.testing.assert_allclose(board.signed_distance(np.array([[0, 0, 0.9], [0, 0, 0.905], [0, 0, 0.915],
                                                               [0, 0, 0.93], [0, 0, 0.88]])),
                               [-0.01, -0.005, 0.005, 0.02, 0.01], atol=1e-4)
    sheet = trimesh.Trimesh([[-0.5, -0.5, 1], [0.5, -0.5, 1], [0.5, 0.5, 1], [-0.5, 0.5, 1]], [[0, 1, 2], [0, 2, 3]])
    assert not closed_faces(sheet).any()
    field = ReceptacleDistanceField(sheet, shell_half_thickness=0.01)
    # an open sheet is a 2 cm shell, the same from both sides
    np.testing.assert_allclose(field.signed_distance(np.array([[0, 0, 1.005], [0, 0, 0.995], [0, 0, 1.03],
                                                               [0, 0, 0.97]])), [-0.005, -0.005, 0.02, 0.02],
                               atol=1e-4)


@pytest.mark.slow
def test_overlapping_parts_and_t_junction_cracks_give_the_same_field():
    shelf = scenes.shelf_unit()
    assert closed_faces(shelf).all()
    cracked = scenes.subdivide_to(shelf, 20001)  # T-junctions: not watertight any more, same geometry
    assert not cracked.is_watertight
    a, b = ReceptacleDistanceField(shelf), ReceptacleDistanceField(cracked)
    probe = np.array([[0, 0, 0.89], [0, -0.05, 1.0], [0.39, 0, 1.0], [0, 0.19, 1.0], [0, -0.5, 1.0], [0, 0, 0.04]])
    expected = [-0.01, 0.1, -0.01, -0.01, 0.1, -0.04]  # in a board, in a cubby (clamped), in a side, in the
    np.testing.assert_allclose(a.signed_distance(probe), expected, atol=2e-3)  # back, in front, in the plinth
    pts = RNG.uniform([-0.5, -0.3, 0.0], [0.5, 0.3, 1.9], (5000, 3))
    diff = np.abs(a.signed_distance(pts) - b.signed_distance(pts))
    # where parts touch (a board's back face on the back panel's front face) the nearest face, and with it the
    # sign of the first cell, may differ: a handful of points, within two cells of the joint
    assert np.percentile(diff, 99.5) < 1e-3 and diff.max() < 0.02


def test_gradients_point_out_of_the_furniture():
    field = ReceptacleDistanceField(scenes.box((0.4, 0.3, 0.2), (0, 0, 0.5)))
    p = torch.tensor([[0.05, 0.02, 0.595], [0.05, 0.02, 0.61], [0.195, 0.0, 0.5]], requires_grad=True)
    d = field(p)
    d.sum().backward()
    g = p.grad.numpy()
    np.testing.assert_allclose(g[0] / np.linalg.norm(g[0]), [0, 0, 1], atol=0.05)
    np.testing.assert_allclose(g[1] / np.linalg.norm(g[1]), [0, 0, 1], atol=0.05)
    np.testing.assert_allclose(g[2] / np.linalg.norm(g[2]), [1, 0, 0], atol=0.05)
    assert 0.8 < np.linalg.norm(g[1]) < 1.2
    assert field(torch.zeros(4, 5, 3)).shape == (4, 5)


def test_surface_points_cover_every_triangle_densely():
    mesh = scenes.box((1.0, 0.02, 0.5), (0, 0, 0))
    pts, faces = surface_points(mesh, 0.01)
    probe, _ = trimesh.sample.sample_surface(mesh, 2000, seed=1)
    from scipy.spatial import cKDTree

    gap, _ = cKDTree(pts).query(probe)
    assert gap.max() < 0.01
    assert set(faces) == set(range(len(mesh.faces)))


def test_the_field_is_built_once_per_cached_scene():
    scene = ObstacleScene.from_meshes([scenes.table()])
    first = scene.distance_field
    assert first is scene.distance_field
    assert ObstacleScene.from_meshes([]).distance_field is None
