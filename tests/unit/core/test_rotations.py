"""Rotation conventions: the two 6D layouts of the research notes, axis-angle round trips, mirroring."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from service.core import rotations as rot


@pytest.fixture
def mats() -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return rot.random_rotation_matrices(500, generator=g)


def test_random_rotations_are_rotations(mats):
    eye = torch.eye(3, dtype=mats.dtype)
    assert torch.allclose(mats @ mats.transpose(-1, -2), eye.expand_as(mats), atol=1e-12)
    assert torch.allclose(torch.linalg.det(mats), torch.ones(len(mats), dtype=mats.dtype), atol=1e-12)


def test_cgrasp_6d_is_first_two_columns_row_major():
    r = torch.arange(9, dtype=torch.float64).reshape(3, 3)
    six = rot.matrix_to_cgrasp_6d(r)
    # (R00, R01, R10, R11, R20, R21)
    assert six.tolist() == [0.0, 1.0, 3.0, 4.0, 6.0, 7.0]


def test_creach_6d_is_first_two_rows():
    r = torch.arange(9, dtype=torch.float64).reshape(3, 3)
    assert rot.matrix_to_creach_6d(r).tolist() == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]


def test_cgrasp_6d_decoding_uses_columns():
    # Raw columns a1 = (2, 0, 0) and a2 = (1, 3, 0): b1 = x, b2 = y, b3 = z → identity.
    six = torch.tensor([2.0, 1.0, 0.0, 3.0, 0.0, 0.0], dtype=torch.float64)
    assert torch.allclose(rot.cgrasp_6d_to_matrix(six), torch.eye(3, dtype=torch.float64))
    # Columns a1 = y, a2 = z → R = [y | z | x] as columns.
    six = torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    expected = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(rot.cgrasp_6d_to_matrix(six), expected)


def test_creach_6d_decoding_uses_rows():
    six = torch.tensor([0.0, 1.0, 0.0, 0.0, 0.0, 1.0], dtype=torch.float64)  # rows y, z
    expected = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(rot.creach_6d_to_matrix(six), expected)


def test_6d_round_trips(mats):
    assert torch.allclose(rot.cgrasp_6d_to_matrix(rot.matrix_to_cgrasp_6d(mats)), mats, atol=1e-12)
    assert torch.allclose(rot.creach_6d_to_matrix(rot.matrix_to_creach_6d(mats)), mats, atol=1e-12)


def test_the_two_6d_conventions_differ(mats):
    # Decoding a CGrasp code with the CReach decoder gives Rᵀ, not R.
    wrong = rot.creach_6d_to_matrix(rot.matrix_to_cgrasp_6d(mats).reshape(-1, 3, 2).transpose(-1, -2).reshape(-1, 6))
    assert torch.allclose(wrong, mats.transpose(-1, -2), atol=1e-12)
    assert not torch.allclose(rot.creach_6d_to_matrix(rot.matrix_to_cgrasp_6d(mats)), mats, atol=1e-3)


def test_6d_decoding_orthonormalises_noisy_input(mats):
    g = torch.Generator().manual_seed(1)
    noisy = rot.matrix_to_cgrasp_6d(mats) * 3.0 + 0.05 * torch.randn(len(mats), 6, generator=g, dtype=mats.dtype)
    r = rot.cgrasp_6d_to_matrix(noisy)
    eye = torch.eye(3, dtype=r.dtype).expand_as(r)
    assert torch.allclose(r @ r.transpose(-1, -2), eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(r), torch.ones(len(r), dtype=r.dtype), atol=1e-10)
    # Column 0 keeps the direction of the raw first column.
    a1 = noisy.reshape(-1, 3, 2)[..., 0]
    assert torch.allclose(r[..., 0], a1 / a1.norm(dim=-1, keepdim=True), atol=1e-10)


def test_axis_angle_known_values():
    aa = torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64)
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(rot.axis_angle_to_matrix(aa), expected, atol=1e-12)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(rot.axis_angle_to_matrix(torch.zeros(3, dtype=torch.float64)), eye)


def test_axis_angle_round_trips(mats):
    aa = rot.matrix_to_axis_angle(mats)
    assert torch.all(aa.norm(dim=-1) <= math.pi + 1e-9)
    assert torch.allclose(rot.axis_angle_to_matrix(aa), mats, atol=1e-10)
    g = torch.Generator().manual_seed(2)
    dirs = torch.nn.functional.normalize(torch.randn(200, 3, generator=g, dtype=torch.float64), dim=-1)
    angles = torch.rand(200, 1, generator=g, dtype=torch.float64) * (math.pi - 1e-3)
    aa = dirs * angles
    assert torch.allclose(rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(aa)), aa, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, math.pi - 1e-6, math.pi])
def test_axis_angle_edge_angles(angle):
    axis = torch.tensor([1.0, 2.0, -2.0], dtype=torch.float64) / 3.0
    r = rot.axis_angle_to_matrix(axis * angle)
    back = rot.axis_angle_to_matrix(rot.matrix_to_axis_angle(r))
    assert torch.allclose(back, r, atol=1e-8)


def test_axis_angle_gradient_finite_at_zero():
    aa = torch.zeros(4, 3, dtype=torch.float64, requires_grad=True)
    rot.axis_angle_to_matrix(aa).sum().backward()
    assert torch.isfinite(aa.grad).all()


def test_numpy_in_numpy_out():
    aa = np.array([[0.1, -0.2, 0.3]])
    r = rot.axis_angle_to_matrix(aa)
    assert isinstance(r, np.ndarray) and r.shape == (1, 3, 3)
    np.testing.assert_allclose(rot.matrix_to_axis_angle(r), aa, atol=1e-12)


def test_euler_is_rz_ry_rx():
    ang = torch.tensor([30.0, 45.0, 60.0], dtype=torch.float64)
    rx = rot.axis_angle_to_matrix(torch.tensor([math.radians(30), 0, 0], dtype=torch.float64))
    ry = rot.axis_angle_to_matrix(torch.tensor([0, math.radians(45), 0], dtype=torch.float64))
    rz = rot.axis_angle_to_matrix(torch.tensor([0, 0, math.radians(60)], dtype=torch.float64))
    assert torch.allclose(rot.euler_xyz_degrees_to_matrix(ang), rz @ ry @ rx, atol=1e-12)


def test_mirror_axis_angle_matches_matrix_conjugation(mats):
    m = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=mats.dtype))
    assert torch.allclose(rot.mirror_matrix(mats), m @ mats @ m)
    aa = rot.matrix_to_axis_angle(mats)
    assert torch.allclose(rot.axis_angle_to_matrix(rot.mirror_axis_angle(aa)), m @ mats @ m, atol=1e-10)


def test_geodesic_angle(mats):
    rz = rot.axis_angle_to_matrix(torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64))
    assert torch.allclose(rot.geodesic_angle(mats, mats @ rz), torch.full((len(mats),), 0.7, dtype=mats.dtype),
                          atol=1e-7)


def test_shortest_arc_takes_a_to_b_about_their_normal():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(200, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = rng.normal(size=(200, 3))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    r = rot.shortest_arc(a, b)
    assert isinstance(r, np.ndarray) and r.shape == (200, 3, 3)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", r, a), b, atol=1e-12)
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    normal = np.cross(a, b)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", r, normal), normal, atol=1e-12)  # the axis stays
    # the angle turned is the angle between a and b, no more
    angle = rot.geodesic_angle(np.broadcast_to(np.eye(3), r.shape).copy(), r)
    np.testing.assert_allclose(angle, np.arccos(np.clip((a * b).sum(1), -1, 1)), atol=1e-7)
    ta, tb = torch.as_tensor(a, dtype=torch.float32), torch.as_tensor(b, dtype=torch.float32)
    assert torch.allclose(rot.shortest_arc(ta, tb) @ ta[..., None], tb[..., None], atol=1e-5)
