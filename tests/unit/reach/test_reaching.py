"""CReach placement: canonical conditions and the exact way back to world-frame SMPL-X parameters."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.core import rotations
from service.core.bodies.registry import BodyModels
from service.core.errors import CoreError
from service.core.nets import creach
from service.core.reach.pipeline import measure_reach
from service.core.reach.placement import CANONICAL_FROM_WORLD, canonical_conditions, world_from_canonical, yaw_to_plus_y

RNG = np.random.default_rng(3)


@pytest.fixture(scope="module")
def body():
    models = BodyModels()
    return models.get("standin-smplx-neutral")


def test_yaw_takes_each_floor_direction_onto_plus_y():
    a = RNG.uniform(0, 2 * np.pi, 50)
    h = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", yaw_to_plus_y(h), h), np.tile([0, 1, 0], (50, 1)), atol=1e-12)


def test_canonical_conditions():
    targets = np.array([[0.3, -1.0, 0.9], [2.0, 1.0, 0.2]])
    approach = np.array([[1.0, 0.0, 0.5], [-0.2, -0.3, -0.4]])
    c = canonical_conditions(targets, approach)
    np.testing.assert_allclose(c.wrist_height[:, 0], [0.9, 0.2])
    unit = approach / np.linalg.norm(approach, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(c.direction, axis=1), 1.0)
    np.testing.assert_allclose(c.direction[:, 1], unit[:, 2])  # canonical y is world up
    np.testing.assert_allclose(c.direction[:, 0], 0.0, atol=1e-12)  # the arm comes straight from the body's front
    assert (c.direction[:, 2] < 0).all()  # ... pointing back towards the body, which faces +z
    # the way back (Rzᵀ·Mᵀ) turns the canonical direction into the requested approach again
    np.testing.assert_allclose(np.einsum("nji,kj,nk->ni", c.yaw, CANONICAL_FROM_WORLD, c.direction), unit, atol=1e-12)
    with pytest.raises(CoreError):
        canonical_conditions(targets[:1], [[0.0, 0.0, 1.0]])


def test_world_from_canonical_puts_the_wrist_on_the_target_along_the_approach(body):
    """Pose a body in the canonical frame with its right wrist at (0, h, 0), choose any world target and yaw:
    the moved body has its wrist on the target and its arm along the rotated direction, exactly."""
    n = 4
    pose = RNG.normal(0, 0.3, (n, 63))
    orient_c = rotations.axis_angle_to_matrix(torch.as_tensor(RNG.normal(0, 0.3, (n, 3)))).numpy()
    params = {"body_pose": pose, "global_orient": rotations.matrix_to_axis_angle(torch.as_tensor(orient_c)).numpy()}
    with torch.no_grad():
        j = body(**{k: torch.as_tensor(v, dtype=body.dtype) for k, v in params.items()}).joints.double().numpy()
    h = RNG.uniform(0.3, 1.8, n)
    transl_c = np.stack([np.zeros(n), h, np.zeros(n)], 1) - j[:, 21]  # right wrist onto (0, h, 0)
    arm_c = creach.arm_direction(torch.as_tensor(j), "right").numpy()
    targets = RNG.uniform([-2, -2, 0.0], [2, 2, 0.0], (n, 3))
    targets[:, 2] = h
    yaw = yaw_to_plus_y(np.stack([np.cos(a := RNG.uniform(0, 6.3, n)), np.sin(a), np.zeros(n)], 1))
    pelvis = body.rest_joints(torch.zeros(n, 10, dtype=body.dtype))[:, 0].double().numpy()
    orient_w, transl_w = world_from_canonical(orient_c, transl_c, pelvis, targets, yaw, h[:, None])
    world = {**params, "global_orient": rotations.matrix_to_axis_angle(torch.as_tensor(orient_w)).numpy(),
             "transl": transl_w}
    arm_w, wrist_err = measure_reach(body, world, targets, "right")
    np.testing.assert_allclose(wrist_err, 0.0, atol=1e-5)
    expected = np.einsum("nji,kj,nk->ni", yaw, CANONICAL_FROM_WORLD, arm_c)  # Rzᵀ·Mᵀ·arm
    np.testing.assert_allclose(arm_w, expected, atol=1e-5)


