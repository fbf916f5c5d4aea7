"""Closest points on triangles, checked against trimesh's own implementation (an independent oracle)."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from service.core.geometry.triangles import closest_points, distance_to_triangles


def _cases(n: int = 2000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random triangles (some thin slivers) and points around them: every Voronoi region is hit."""
    g = np.random.default_rng(seed)
    tri = g.normal(size=(n, 3, 3))
    tri[::7, 2] = tri[::7, 0] + 1e-3 * g.normal(size=(len(tri[::7]), 3))  # slivers
    return g.normal(size=(n, 3)) * 2.0, tri


def test_closest_points_match_trimesh_and_their_barycentrics_rebuild_them():
    p, tri = _cases()
    ours, bary = (x.numpy() for x in closest_points(torch.as_tensor(p), torch.as_tensor(tri)))
    oracle = trimesh.triangles.closest_point(tri, p)
    assert np.abs(np.linalg.norm(p - ours, axis=1) - np.linalg.norm(p - oracle, axis=1)).max() < 1e-9
    assert np.abs(ours - oracle).max() < 1e-6
    assert np.allclose(bary.sum(1), 1.0) and (bary > -1e-9).all()
    assert np.allclose((bary[..., None] * tri).sum(1), ours, atol=1e-9)


def test_distances_and_broadcasting():
    p, tri = _cases(500, 1)
    d = distance_to_triangles(p, tri)
    assert np.allclose(d, np.linalg.norm(p - trimesh.triangles.closest_point(tri, p), axis=1), atol=1e-9)
    # points [N, 1, 3] against k triangles each [N, k, 3, 3]
    k = np.stack([tri, np.roll(tri, 1, 0)], 1)
    near, _ = closest_points(torch.as_tensor(p[:, None]), torch.as_tensor(k))
    assert near.shape == (500, 2, 3)
    assert np.allclose(np.linalg.norm(p - near[:, 0].numpy(), axis=1), d, atol=1e-12)
    # a point on a triangle is its own nearest point
    on = tri.mean(1)
    assert distance_to_triangles(on, tri).max() < 1e-9  # (slivers: a little round-off)


def test_the_compiled_offset_is_the_torch_routine_s():
    from service.core.geometry.triangles import triangle_offset

    p, tri = _cases(seed=3)
    tri = np.ascontiguousarray(tri)
    ours = np.array([triangle_offset(p[i, 0], p[i, 1], p[i, 2], tri, i) for i in range(len(p))])
    nearest, _ = closest_points(torch.as_tensor(p), torch.as_tensor(tri))
    np.testing.assert_allclose(ours, p - nearest.numpy(), atol=1e-12)
    oracle = trimesh.triangles.closest_point(tri, p)
    assert np.abs(np.linalg.norm(ours, axis=1) - np.linalg.norm(p - oracle, axis=1)).max() < 1e-9


def test_nearest_of_triangles_is_the_least_exact_distance():
    from service.core.geometry.triangles import nearest_of_triangles

    p, tri = _cases(n=600, seed=5)
    faces = np.random.default_rng(6).integers(0, len(tri), size=(len(p), 4))
    want = distance_to_triangles(np.repeat(p, 4, axis=0), tri[faces.reshape(-1)]).reshape(-1, 4).min(1)
    np.testing.assert_allclose(nearest_of_triangles(p, faces, np.ascontiguousarray(tri)), want, rtol=1e-12,
                               atol=1e-15)
