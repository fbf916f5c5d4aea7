"""Signed distances: exact magnitudes against analytic shapes, winding-number signs on closed and open meshes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from service.core.geometry.sdf import MeshSDF, signed_distance
from tests.helpers.meshes import two_boxes

HALF = np.array([0.05, 0.03, 0.02])


def box_sdf(p: np.ndarray, half: np.ndarray = HALF) -> np.ndarray:
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(1), 0.0)
    return outside + inside


@pytest.fixture(scope="module")
def box() -> trimesh.Trimesh:
    return trimesh.creation.box(2 * HALF)


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    return np.random.default_rng(0).uniform(-0.09, 0.09, (3000, 3))


def test_box_signed_distance_is_exact(box, points):
    sd, report = signed_distance(points, box.vertices, box.faces)
    np.testing.assert_allclose(sd, box_sdf(points), atol=1e-12)
    assert report.watertight and report.winding_consistent and report.repairs == ()


def test_fine_mesh_fast_winding_matches_exact(points):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.06)
    fast = MeshSDF(sphere.vertices, sphere.faces, inside="winding")
    exact = MeshSDF(sphere.vertices, sphere.faces, exact=True)
    assert fast.report.method == "fast_winding_number" and exact.report.method == "winding_number"
    w_fast, w_exact = fast.winding_number(points), exact.winding_number(points[:300])
    np.testing.assert_allclose(w_exact, sphere.contains(points[:300]).astype(float), atol=1e-9)
    assert np.abs(w_fast[:300] - w_exact).max() < 0.05
    assert np.array_equal(fast.contains(points), sphere.contains(points))
    # distance magnitude against brute force over every triangle
    d_fast = fast.unsigned_distance(points[:200])
    np.testing.assert_allclose(d_fast, exact.unsigned_distance(points[:200]), atol=1e-12)
    r = np.linalg.norm(points[:200], axis=1)
    assert np.abs(d_fast - np.abs(r - 0.06)).max() < 0.004  # icosphere facets sit inside the true sphere


def brute_force_winding(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Σ over every face of its signed solid angle / 4π (the oracle: numpy, no hierarchy)."""
    x = mesh.triangles[None] - points[:, None, None]  # [N, F, 3 corners, 3]
    a, b, c = x[:, :, 0], x[:, :, 1], x[:, :, 2]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    num = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc + np.einsum("nfi,nfi->nf", a, c) * lb
           + np.einsum("nfi,nfi->nf", b, c) * la)
    return (2.0 * np.arctan2(num, den)).sum(1) / (4 * np.pi)


def test_fast_winding_number_of_an_open_mesh_matches_the_brute_force_sum():
    cup = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=48).subdivide().subdivide()
    top = np.flatnonzero(cup.triangles_center[:, 2] > 0.05 - 1e-9)
    cup = trimesh.Trimesh(cup.vertices, np.delete(cup.faces, top, axis=0))  # no lid
    pts = np.random.default_rng(3).uniform(-0.07, 0.07, (400, 3))
    fast, exact = MeshSDF(cup.vertices, cup.faces), MeshSDF(cup.vertices, cup.faces, exact=True)
    assert fast.report.method == "fast_winding_number"
    oracle = brute_force_winding(pts, fast.mesh)
    np.testing.assert_allclose(exact.winding_number(pts), oracle, atol=1e-9)  # one cluster, near every point
    assert np.abs(fast.winding_number(pts) - oracle).max() < 0.05
    sure = np.abs(oracle - 0.5) > 0.1
    assert np.array_equal(fast.contains(pts)[sure], oracle[sure] > 0.5)


def test_points_on_vertices_edges_and_faces(box):
    sdf = MeshSDF(box.vertices, box.faces)
    on = np.array([[0.05, 0.03, 0.02], [0.05, 0.0, 0.02], [0.0, 0.0, 0.02], [0.05, 0.01, 0.0]])
    np.testing.assert_allclose(sdf.unsigned_distance(on), 0.0, atol=1e-12)
    near = np.array([[0.0, 0.0, 0.021], [0.0, 0.0, 0.019], [0.06, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(sdf.signed_distance(near), [0.001, -0.001, 0.01, -0.02], atol=1e-12)


def test_open_mesh_keeps_sensible_signs(box, points):
    # Remove two of the twelve triangles: a hole in the top face. Ray parity breaks; winding numbers do not.
    top = np.where(np.isclose(box.triangles_center[:, 2], HALF[2]))[0]
    keep = np.setdiff1d(np.arange(len(box.faces)), top[:1])
    holey = MeshSDF(box.vertices, box.faces[keep])
    assert not holey.report.watertight
    expected = box_sdf(points)
    sd = holey.signed_distance(points)
    clear = np.abs(expected) > 0.01  # away from the hole's rim
    far_from_hole = points[:, 2] < 0.0
    ok = clear & far_from_hole
    assert np.array_equal(np.sign(sd[ok]), np.sign(expected[ok]))
    inside_deep = box_sdf(points) < -0.01
    assert np.mean(sd[inside_deep] < 0) > 0.95


def test_inverted_and_inconsistent_meshes_are_repaired_and_reported(box):
    inverted = MeshSDF(box.vertices, box.faces[:, ::-1])
    assert "invert" in inverted.report.repairs
    assert inverted.signed_distance(np.zeros((1, 3)))[0] == pytest.approx(-0.02)
    faces = box.faces.copy()
    faces[3] = faces[3, ::-1]
    mixed = MeshSDF(box.vertices, faces)
    assert not mixed.report.winding_consistent and "fix_winding" in mixed.report.repairs
    assert mixed.signed_distance(np.zeros((1, 3)))[0] == pytest.approx(-0.02)
    assert mixed.report.as_dict()["repairs"] == list(mixed.report.repairs)


def test_duplicate_sheets_and_two_components():
    both = two_boxes(0.1)
    sdf = MeshSDF(both.vertices, both.faces)
    sd = sdf.signed_distance(np.array([[0.0, 0, 0], [0.1, 0, 0], [0.05, 0, 0]]))
    np.testing.assert_allclose(sd, [-0.02, -0.02, 0.03], atol=1e-12)


def test_empty_mesh_is_refused():
    with pytest.raises(ValueError):
        MeshSDF(np.zeros((3, 3)), np.zeros((0, 3), dtype=int))


def test_inside_method_is_chosen_by_watertightness_and_methods_agree(box, points):
    closed = MeshSDF(box.vertices, box.faces)
    assert closed.report.method == "ray_parity"
    winding = MeshSDF(box.vertices, box.faces, inside="winding")
    assert winding.report.method == "fast_winding_number"
    assert np.array_equal(closed.contains(points), winding.contains(points))
    assert np.array_equal(closed.contains(points), box_sdf(points) < 0)
    open_box = MeshSDF(box.vertices, box.faces[1:])
    assert open_box.report.method == "fast_winding_number" and not open_box.report.watertight
    with pytest.raises(ValueError):
        MeshSDF(box.vertices, box.faces, inside="magic")


def test_max_distance_caps_far_values_only(box, points):
    sdf = MeshSDF(box.vertices, box.faces)
    capped = sdf.signed_distance(points, max_distance=0.01)
    exact = box_sdf(points)
    near = np.abs(exact) <= 0.01
    np.testing.assert_allclose(capped[near], exact[near], atol=1e-12)
    np.testing.assert_allclose(capped[~near], 0.01 * np.sign(exact[~near]), atol=1e-12)


def test_max_distance_skips_far_points_exactly():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    sdf = MeshSDF(sphere.vertices, sphere.faces)
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-0.06, 0.06, (300, 3)), rng.uniform(0.2, 0.5, (300, 3))])
    full = sdf.signed_distance(pts)
    capped = sdf.signed_distance(pts, max_distance=0.005)
    np.testing.assert_allclose(capped, np.clip(full, -0.005, 0.005), atol=1e-12)


@pytest.mark.parametrize("case", ["closed", "open", "inverted storage pod"])
def test_the_structure_survives_its_arrays_and_answers_the_same(box, points, case):
    """What the disk cache stores of a scene's exact distances: loaded back, the same distances, winding numbers and
    inside tests as the structure that was built (and its report)."""
    from service.procedural import scenes

    if case == "closed":
        v, f, pts = box.vertices, box.faces, points
    elif case == "open":
        v, f, pts = box.vertices, box.faces[1:], points
    else:
        pod = scenes.storage_pod(levels=2, columns=2, rows=2, height=0.7, free=(1, 1)).receptacle
        v, f = pod.vertices, pod.faces[:, ::-1]  # every part turned inside out: repaired, and reported
        pts = np.random.default_rng(1).uniform(pod.bounds[0] - 0.05, pod.bounds[1] + 0.05, (3000, 3))
    built = MeshSDF(v, f)
    built.drop_mesh_cache()
    loaded = MeshSDF.from_arrays(built.to_arrays())
    assert loaded.report == built.report
    assert np.array_equal(loaded.signed_distance(pts), built.signed_distance(pts))
    assert np.array_equal(loaded.signed_distance(pts, max_distance=0.01), built.signed_distance(pts, max_distance=0.01))
    assert np.array_equal(loaded.winding_number(pts), built.winding_number(pts))
    assert np.array_equal(loaded.contains(pts), built.contains(pts))
    assert loaded.nbytes() > 0



def test_where_the_two_parity_rays_disagree_the_winding_number_decides(monkeypatch):
    """A ray test that counts one crossing too many on every forward ray (as repeated casts can at an edge or a
    vertex): forwards and backwards disagree everywhere, and the winding number must decide. (trimesh's own test
    casts such points again in a random direction, and calls those that disagree again outside.)"""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    sdf = MeshSDF(mesh.vertices, mesh.faces)
    assert sdf.report.method == "ray_parity"
    pts = np.random.default_rng(5).uniform(-0.06, 0.06, (400, 3))
    pts = pts[np.abs(np.linalg.norm(pts, axis=1) - 0.05) > 0.002]  # none on the surface
    honest = sdf.contains(pts)
    assert np.array_equal(honest, np.linalg.norm(pts, axis=1) < 0.05)
    cast = mesh.ray.intersects_location

    def one_too_many(origins, directions, **kwargs):
        loc, ray, tri = cast(origins, directions, **kwargs)
        forward = np.arange(len(origins) // 2)  # the first half of the rays are the forward ones
        return np.vstack([loc, origins[forward]]), np.concatenate([ray, forward]), np.concatenate([tri, forward])

    monkeypatch.setattr(mesh.ray, "intersects_location", one_too_many)
    assert np.array_equal(sdf.contains(pts), honest)


def test_boundary_sides_leave_out_buried_faces_and_turn_inverted_normals():
    from service.core.geometry.sdf import boundary_sides

    both = two_boxes(0.02)  # overlapping: the first's +x face lies inside the second, the second's −x face inside it
    sdf = MeshSDF(both.vertices, both.faces)
    points = np.array([[0.02, 0.0, 0.0], [0.0, 0.0, 0.0], [-0.02, 0.0, 0.0], [-0.02, 0.0, 0.0], [0.03, 0.0, 0.02]])
    normals = np.array([[1.0, 0, 0], [-1.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0], [0.0, 0, 1]])
    turned, on = boundary_sides(sdf, points, normals)
    # buried: the first's +x face and the second's −x face; on the boundary: the first's −x face (either way
    # round) and the second's top
    np.testing.assert_array_equal(on, [False, False, True, True, True])
    np.testing.assert_array_equal(turned[2:], [[-1.0, 0, 0], [-1.0, 0, 0], [0.0, 0, 1]])


def test_ray_parity_counts_where_closed_parts_overlap_as_inside():
    both = two_boxes(0.02)
    sdf = MeshSDF(both.vertices, both.faces)
    assert sdf.report.method == "ray_parity"  # closed: parity, with the winding number where the parts overlap
    q = np.array([[0.01, 0.0, 0.0], [0.01, 0.015, -0.015], [-0.01, 0.0, 0.0], [0.03, 0.0, 0.0], [0.05, 0.0, 0.0]])
    np.testing.assert_array_equal(sdf.contains(q), [True, True, True, True, False])  # (parity: two crossings)
    np.testing.assert_array_equal(MeshSDF.from_arrays(sdf.to_arrays()).contains(q), sdf.contains(q))
    apart = two_boxes(0.1)
    assert len(MeshSDF(apart.vertices, apart.faces)._parts) == 0  # parts apart: parity alone
