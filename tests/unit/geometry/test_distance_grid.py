"""The compiled grid build against its array formulation (the oracle below, the build as it was written with
numpy, torch and scipy before it was compiled): the same values bit for bit, on closed, open, overlapping, cracked,
tilted and curved meshes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy import ndimage
from scipy.spatial.transform import Rotation

from service.core.geometry.distance_field import ReceptacleDistanceField, closed_faces, surface_points
from service.core.geometry.distance_grid import feature_transform, triangle_distance_squared
from service.core.geometry.mesh import part_labels
from service.core.geometry.triangles import distance_to_triangles
from service.procedural import scenes


def oracle_values(mesh: trimesh.Trimesh, lo: np.ndarray, shape: tuple[int, int, int], resolution: float,
                  band: float, shell_half_thickness: float) -> np.ndarray:
    """The grid [Z, Y, X] by the array formulation."""
    samples, face_idx = surface_points(mesh, resolution / 2.0)
    cell = np.clip(np.rint((samples - lo) / resolution).astype(np.int64), 0, np.asarray(shape) - 1)
    flat = np.ravel_multi_index(cell.T, shape)
    d2 = ((samples - (lo + cell * resolution)) ** 2).sum(1)
    order = np.lexsort((d2, flat))
    first = order[np.r_[True, flat[order][1:] != flat[order][:-1]]]
    rep = np.full(int(np.prod(shape)), -1, dtype=np.int64)
    rep[flat[first]] = first
    occupied = (rep >= 0).reshape(shape)
    nearest_node = ndimage.distance_transform_edt(~occupied, return_distances=False, return_indices=True)
    nearest = rep[np.ravel_multi_index(nearest_node.reshape(3, -1), shape)]
    axes = [lo[k] + resolution * np.arange(shape[k]) for k in range(3)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dist = distance_to_triangles(nodes, mesh.triangles[face_idx[nearest]]).reshape(shape)
    surface = dist <= resolution
    inside = ndimage.binary_fill_holes(surface) & ~surface
    face = face_idx[nearest]
    outward = np.einsum("ij,ij->i", nodes - samples[nearest], mesh.face_normals[face]).reshape(shape)
    solid = closed_faces(mesh, labels=part_labels(mesh))[face].reshape(shape)
    inner = inside | (surface & (outward < 0))
    grid = np.where(solid, np.where(inner, -dist, dist), dist - shell_half_thickness)
    return np.ascontiguousarray(np.clip(grid, -band, band).astype(np.float32).transpose(2, 1, 0))


def tilted(mesh: trimesh.Trimesh, seed: int) -> trimesh.Trimesh:
    m = mesh.copy()
    m.apply_transform(trimesh.transformations.compose_matrix(
        angles=Rotation.random(random_state=seed).as_euler("xyz"), translate=[0.1, -0.2, 0.9]))
    return m


def sheet() -> trimesh.Trimesh:
    return trimesh.Trimesh([[-0.3, -0.3, 1], [0.3, -0.3, 1], [0.3, 0.3, 1], [-0.3, 0.3, 1]], [[0, 1, 2], [0, 2, 3]])


CASES = {
    "box": (lambda: scenes.box((0.4, 0.3, 0.2), (0, 0, 0.5)), {}),
    "open sheet": (sheet, {}),
    "shelf": (scenes.shelf_unit, {"resolution": 0.02}),
    "cracked shelf": (lambda: scenes.subdivide_to(scenes.shelf_unit(width=0.5, height=0.6,
                                                                    shelf_tops=(0.3,)), 3001), {}),
    "tilted shelf": (lambda: tilted(scenes.shelf_unit(width=0.5, height=0.7, shelf_tops=(0.35,)), 1), {}),
    "storage pod": (lambda: scenes.storage_pod(levels=2, columns=2, rows=2, height=0.7, free=(1, 1)).receptacle, {}),
    "cup at 3 mm": (lambda: tilted(scenes.cup(), 2), {"resolution": 0.003, "band": 0.04}),
}


@pytest.mark.parametrize("name", list(CASES))
def test_compiled_build_equals_the_array_formulation(name):
    make, kwargs = CASES[name]
    mesh = make()
    field = ReceptacleDistanceField(mesh, **kwargs)
    expected = oracle_values(mesh, field.lo, field.report.shape, field.resolution, field.band,
                             kwargs.get("shell_half_thickness", 0.01))
    assert field.values_zyx.shape == expected.shape
    assert np.array_equal(field.values_zyx, expected)
    assert field.report.samples == len(surface_points(mesh, field.resolution / 2.0)[0])


def test_triangle_distance_squared_is_the_torch_routines_square():
    rng = np.random.default_rng(0)
    tris = rng.normal(size=(4000, 3, 3)) * rng.uniform(1e-4, 2.0, size=(4000, 1, 1))
    tris[::7, 2] = tris[::7, 0] + 1e-12  # slivers
    pts = rng.normal(size=(4000, 3))
    expected = distance_to_triangles(pts, tris)
    squared = np.array([triangle_distance_squared(p[0], p[1], p[2], tris, f) for f, p in enumerate(pts)])
    assert np.array_equal(torch.sqrt(torch.from_numpy(squared)).numpy(), expected)


def feature_cases() -> list[np.ndarray]:
    """Random grids of every density, and lattices, planes and lines of features (many equidistant ones)."""
    rng = np.random.default_rng(7)
    cases = []
    for density in (0.001, 0.01, 0.05, 0.3):
        for _ in range(4):
            occ = rng.random(tuple(rng.integers(2, 33, 3))) < density
            occ[tuple(int(rng.integers(0, n)) for n in occ.shape)] = True
            cases.append(occ)
    for step in (3, 4, 7):
        for cut in (np.s_[::step, ::step, ::step], np.s_[::step, :, :], np.s_[:, ::step, 3], np.s_[5, 6, ::step]):
            occ = np.zeros((23, 26, 29), dtype=bool)
            occ[cut] = True
            cases.append(occ)
    return cases


def test_feature_transform_is_scipys_to_the_index_ties_included():
    for occ in feature_cases():
        expected = ndimage.distance_transform_edt(~occ, return_distances=False, return_indices=True)
        assert np.array_equal(feature_transform(occ), expected), occ.shape
