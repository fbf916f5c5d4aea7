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


def test_a_field_survives_its_arrays_and_a_second_scene_loads_it_from_the_disk_cache(tmp_path):
    from service.core.cache import DiskCache

    shelf = scenes.shelf_unit(width=0.5, height=0.6, shelf_tops=(0.3,))
    built = ReceptacleDistanceField(shelf)
    again = ReceptacleDistanceField.from_arrays(built.to_arrays())
    assert np.array_equal(again.values_zyx, built.values_zyx) and again.report == built.report
    pts = torch.as_tensor(RNG.uniform(-0.4, 0.4, (500, 3)))
    assert torch.equal(again(pts), built(pts))

    store = DiskCache(tmp_path)
    first = ObstacleScene.from_meshes([shelf], store=store).distance_field  # built and written
    second = ObstacleScene.from_meshes([shelf.copy()], store=store).distance_field  # another process's scene
    assert store.misses == 1 and store.hits == 1
    assert np.array_equal(first.values_zyx, second.values_zyx) and np.array_equal(second.values_zyx,
                                                                                   built.values_zyx)


def test_the_grid_near_a_region_keeps_whole_parts_that_reach_into_it():
    near_box, far_box = scenes.box((0.4, 0.4, 0.4), (0, 0, 0.2)), scenes.box((0.4, 0.4, 0.4), (9.0, 0, 0.2))
    scene = ObstacleScene.from_meshes([near_box, far_box])
    region = (np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 3.0]))
    assert scene.faces_near(None) is None
    assert len(scene.faces_near(region)) == len(near_box.faces)
    assert scene.faces_near((region[0] - 9, region[1] + 9)) is None  # every part reaches in: the whole scene
    assert scene.faces_near((region[0] + 50, region[1] + 50)).size == 0
    near = scene.distance_field_near(region, cell_key="0,0")
    alone = ReceptacleDistanceField(near_box)
    assert np.array_equal(near.values_zyx, alone.values_zyx)  # the far box is not in the grid at all
    assert scene.distance_field_near(region, cell_key="0,0") is near
    assert scene.distance_field_near((region[0] + 50, region[1] + 50), cell_key="far") is None
    assert scene.nbytes() > near.values_zyx.nbytes


def test_a_grid_of_every_part_takes_the_part_labels_the_scene_already_has(monkeypatch):
    from service.core.geometry import distance_field as df

    near_box, other_box = scenes.box((0.4, 0.4, 0.4), (0, 0, 0.2)), scenes.box((0.3, 0.3, 0.3), (0.9, 0, 0.15))
    scene = ObstacleScene.from_meshes([near_box, other_box])
    region = (np.array([-1.0, -1.0, -1.0]), np.array([2.0, 1.0, 3.0]))  # both boxes reach in
    assert scene.faces_near(region) is None  # (the scene's part labels are now known)
    calls, original = [], df.part_labels
    monkeypatch.setattr(df, "part_labels", lambda mesh: calls.append(mesh) or original(mesh))
    built = scene.distance_field_near(region, cell_key="both")
    assert calls == []
    assert np.array_equal(built.values_zyx, ReceptacleDistanceField(scene.mesh).values_zyx) and len(calls) == 1


def test_watertight_parts_agree_with_trimesh_part_by_part():
    from service.core.geometry.mesh import part_labels, watertight_parts

    pod = scenes.storage_pod(levels=2, columns=2, rows=2, height=0.7, free=(1, 1)).receptacle
    sheet = trimesh.creation.box((0.3, 0.3, 0.3))
    sheet = trimesh.Trimesh(sheet.vertices + np.array([2.0, 0, 0]), sheet.faces[2:], process=False)  # an open box
    mesh = trimesh.util.concatenate([pod, sheet])
    labels = part_labels(mesh)
    expected = [mesh.submesh([np.flatnonzero(labels == k)], append=True).is_watertight for k in range(labels.max() + 1)]
    assert watertight_parts(mesh.faces, labels).tolist() == expected
    assert not all(expected) and any(expected)


def test_part_bounds_are_each_parts_box_and_a_second_process_reads_them_from_disk(tmp_path):
    from service.core.cache import DiskCache
    from service.core.geometry.scene import part_bounds

    pod = scenes.storage_pod(levels=2, columns=2, rows=2, height=0.7, free=(1, 1)).receptacle
    parts = part_bounds(pod)
    for label in range(len(parts["lo"])):
        tris = pod.triangles[parts["labels"] == label]
        assert np.array_equal(parts["lo"][label], tris.min((0, 1))) and np.array_equal(parts["hi"][label],
                                                                                      tris.max((0, 1)))
    assert len(parts["lo"]) == len(pod.split(only_watertight=False))
    store = DiskCache(tmp_path)
    region = (pod.bounds[0] - 0.01, pod.bounds[0] + 0.05)  # one corner: a few parts
    first = ObstacleScene.from_meshes([pod], store=store).faces_near(region)
    second = ObstacleScene.from_meshes([pod.copy()], store=store).faces_near(region)
    assert 0 < len(first) < len(pod.faces) and np.array_equal(first, second)
    assert (store.misses, store.hits) == (1, 1)


def test_a_scene_forgets_trimeshs_caches_and_its_exact_distances_go_with_it(bundle):
    from service.core.wholebody.scene_data import exact_scene_sdf

    shelf = scenes.shelf_unit()
    scene = ObstacleScene.from_meshes([shelf])
    assert not scene.mesh._cache.cache  # the caster is built, trimesh's arrays are gone
    before = scene.nbytes()
    sdf = exact_scene_sdf(bundle, scene)
    assert exact_scene_sdf(bundle, scene) is sdf and scene.nbytes() >= before + sdf.nbytes()
    pts = RNG.uniform([-0.5, -0.3, 0.0], [0.5, 0.3, 1.9], (300, 3))
    from service.core.geometry.sdf import MeshSDF

    assert np.array_equal(sdf.signed_distance(pts), MeshSDF(shelf.vertices, shelf.faces).signed_distance(pts))
