"""BPS basis (ours, reproducible) and encoding as CGrasp does it."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from service.core.nets import bps


def test_shipped_basis_is_regenerated_byte_identically(tmp_path):
    out = tmp_path / "basis.npz"
    card = bps.build_basis_file(out)
    shipped = bps.DEFAULT_BASIS_PATH.read_bytes()
    assert out.read_bytes() == shipped
    assert card["sha256"] == hashlib.sha256(shipped).hexdigest()
    shipped_card = json.loads(bps.DEFAULT_BASIS_PATH.with_suffix(".json").read_text())
    assert shipped_card["sha256"] == card["sha256"] and shipped_card["how_made"]["seed"] == bps.BASIS_SEED


def test_basis_statistics_match_the_official_file():
    b = bps.load_basis()
    norms = np.linalg.norm(b, axis=1)
    assert b.shape == (4096, 3) and b.dtype == np.float64
    assert norms.max() <= 0.15 and norms.max() > 0.149
    assert 0.095 < norms.mean() < 0.105  # official: 0.1001
    assert 0.22 < (norms < 0.075).mean() < 0.29  # official: 0.257 (a uniform ball would give 0.125)
    assert np.linalg.norm(b.mean(0)) < 0.01  # isotropic
    # spatially ordered: kd-tree order is the identity, consecutive points are close
    assert np.array_equal(cKDTree(b, balanced_tree=False).indices, np.arange(4096))
    assert np.linalg.norm(np.diff(b, axis=0), axis=1).mean() < 0.03


def test_other_seeds_give_other_bases():
    assert not np.allclose(bps.make_basis(seed=1), bps.make_basis(seed=2))


def test_official_style_file_loads_and_bad_files_are_refused(tmp_path):
    official = tmp_path / "bps.npz"
    np.savez(official, basis=bps.make_basis(seed=5))
    assert bps.load_basis(official).shape == (4096, 3)
    np.savez(tmp_path / "wrongkey.npz", points=np.zeros((4096, 3)))
    with pytest.raises(bps.BasisError, match="basis"):
        bps.load_basis(tmp_path / "wrongkey.npz")
    np.savez(tmp_path / "wrongshape.npz", basis=np.zeros((100, 3)))
    with pytest.raises(bps.BasisError, match="4096"):
        bps.load_basis(tmp_path / "wrongshape.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(bps.BasisError):
        bps.load_basis(tmp_path / "junk.npz")


def test_encoding_is_the_distance_to_the_nearest_point():
    basis = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.5]])
    cloud = np.array([[0.0, 0.0, 0.1], [0.2, 0.0, 0.0]])
    np.testing.assert_allclose(bps.encode(cloud, basis), [0.1, 0.1, 0.4])
    batch = bps.encode(np.stack([cloud, cloud + 1.0]), basis)
    assert batch.shape == (2, 3)
    np.testing.assert_allclose(batch[0], [0.1, 0.1, 0.4])


def test_prepare_object_points_follows_cgrasp():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.05)  # 162 vertices → needs Loop subdivision
    mesh.apply_translation([0.3, -0.2, 0.1])
    p = bps.prepare_object_points(mesh.vertices, mesh.faces)
    assert p.points.shape == (2048, 3) and p.n_subdivisions == 2
    np.testing.assert_allclose(p.bbox_center, [0.3, -0.2, 0.1], atol=1e-9)
    # bbox-centred; the points are vertices of the subdivided mesh, all distinct
    assert np.abs(p.points.max(0) + p.points.min(0)).max() < 0.01
    assert len(np.unique(p.points, axis=0)) == 2048
    # deterministic for a seed, different for another
    again = bps.prepare_object_points(mesh.vertices, mesh.faces)
    np.testing.assert_array_equal(p.points, again.points)
    other = bps.prepare_object_points(mesh.vertices, mesh.faces, seed=101)
    assert not np.array_equal(p.points, other.points)


def test_rotation_and_mirror():
    box = trimesh.creation.box((0.2, 0.1, 0.04))
    box = box.subdivide().subdivide().subdivide()
    box.apply_translation([0.02, 0.0, 0.0])
    rz = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])[:3, :3]
    p = bps.prepare_object_points(box.vertices, box.faces, rotation=rz)
    ext = p.points.max(0) - p.points.min(0)
    np.testing.assert_allclose(ext, [0.1, 0.2, 0.04], atol=1e-6)  # x and y swapped by the rotation
    m = bps.prepare_object_points(box.vertices, box.faces, mirror=True)
    np.testing.assert_allclose(m.bbox_center, [-0.02, 0.0, 0.0], atol=1e-9)


def test_cgrasp_rescale_rule():
    big = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    p = bps.prepare_object_points(big.vertices, big.faces, cgrasp_rescale=True)
    assert p.scale == pytest.approx(0.08 / 0.5)
    assert np.linalg.norm(p.points, axis=1).max() == pytest.approx(0.08, rel=1e-6)
    assert bps.prepare_object_points(big.vertices, big.faces).scale == 1.0


def test_encode_mesh_of_a_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)  # 2562 vertices
    basis = bps.load_basis()
    feat, prepared = bps.encode_mesh(sphere.vertices, sphere.faces, basis)
    assert feat.shape == (4096,) and prepared.n_subdivisions == 0
    expected = np.abs(np.linalg.norm(basis, axis=1) - 0.05)  # distance to the sphere surface
    assert np.all(feat >= expected - 1e-9)
    assert np.median(feat - expected) < 0.004  # 2048 of 2562 vertices: close to the surface distance


def test_surface_sampling_option():
    box = trimesh.creation.box((0.1, 0.06, 0.04))  # 8 vertices: Loop subdivision would round it off
    p = bps.prepare_object_points(box.vertices, box.faces, sampling="surface")
    assert p.points.shape == (2048, 3) and p.n_subdivisions == 0
    # every sample lies on the box surface: at least one coordinate at its half-extent
    on_face = np.isclose(np.abs(p.points), [0.05, 0.03, 0.02], atol=1e-9).any(1)
    assert on_face.all()
    again = bps.prepare_object_points(box.vertices, box.faces, sampling="surface")
    np.testing.assert_array_equal(p.points, again.points)
    with pytest.raises(ValueError):
        bps.prepare_object_points(box.vertices, box.faces, sampling="poisson")
