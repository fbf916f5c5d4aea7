"""reaching_bodies: the shipped CReach checkpoint, world placement, the Gauss-Newton correction, and its mirror
symmetry, checked against the smplx library's posed bodies."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.core import rotations
from service.core.bodies.joints import smplx_mirror_permutation
from service.core.bodies.layout import SMPLX_PARAMS, SMPLX_POSE_KEYS
from service.core.bundle import ModelBundle
from service.core.errors import CoreError
from service.core.reach.correction import correct_reach
from service.core.reach.pipeline import body_skinner, measure_reach, reaching_bodies
from service.training.synth.reaches import elevation_band

M = torch.tensor([-1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def bundle():
    return ModelBundle.load()


def requests(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Targets 0.2–1.8 m high anywhere on a 2 m square, approach directions of every azimuth and an elevation a
    person can reach at that height (the synthesiser's band)."""
    rng = np.random.default_rng(seed)
    h = rng.uniform(0.2, 1.8, n)
    lo, hi = elevation_band(h)
    az = rng.uniform(0, 2 * np.pi, n)
    el = np.radians(rng.uniform(lo, hi))
    approach = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    targets = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), h], 1)
    return targets, approach


def test_bodies_are_seeded_shaped_and_measured_truthfully(bundle):
    targets, approach = requests(3, 0)
    a = reaching_bodies(bundle, targets, approach, "right", num_samples=2, seed=4)
    b = reaching_bodies(bundle, targets, approach, "right", num_samples=2, seed=4)
    c = reaching_bodies(bundle, targets, approach, "right", num_samples=2, seed=5)
    assert set(a.params) == set(SMPLX_PARAMS)
    for k, dim in SMPLX_PARAMS.items():
        assert a.params[k].shape == (6, dim)
    np.testing.assert_array_equal(a.params["body_pose"], b.params["body_pose"])
    assert not np.allclose(a.params["body_pose"], c.params["body_pose"])
    np.testing.assert_array_equal(a.targets[::2], targets)  # row i's samples are consecutive
    assert a.body_model == "standin-smplx-neutral" and a.gender == "neutral"
    # the reported figures are those of the smplx library's body posed with the returned parameters
    body = bundle.bodies.get(a.body_model)
    arm, err = measure_reach(body, a.params, a.targets, "right")
    np.testing.assert_allclose(arm, a.arm_direction, atol=1e-4)
    np.testing.assert_allclose(err, a.wrist_error_m, atol=1e-4)
    with torch.no_grad():
        v = body(**{k: torch.as_tensor(x, dtype=body.dtype) for k, x in a.params.items()}).vertices
    np.testing.assert_allclose(v[..., 2].min(1).values.numpy(), 0.0, atol=1e-4)


@pytest.mark.parametrize("hand", ["right", "left"])
def test_correction_improves_wrist_and_direction_on_real_samples(bundle, hand):
    targets, approach = requests(24, 1)
    raw = reaching_bodies(bundle, targets, approach, hand, seed=2, correct=False)
    fixed = reaching_bodies(bundle, targets, approach, hand, seed=2)
    np.testing.assert_array_equal(raw.z, fixed.z)  # same network samples, then corrected
    assert fixed.wrist_error_m.mean() < 0.5 * raw.wrist_error_m.mean()
    assert fixed.direction_error_deg.mean() < 0.5 * raw.direction_error_deg.mean()
    assert fixed.wrist_error_m.mean() < 0.035 and fixed.direction_error_deg.mean() < 7.0
    assert np.abs(fixed.lowest_z_m).max() < 1e-6
    # the network alone already reaches roughly (trained, not random weights)
    assert raw.wrist_error_m.mean() < 0.25 and raw.direction_error_deg.mean() < 30.0


def test_correction_of_a_mirrored_body_is_the_mirrored_correction(bundle):
    """Left = exact mirror of right: mirror a right reach through x = 0 (M·R·M per joint, slots swapped, transl
    and targets x-negated), correct it as a left reach, and get the mirror of the corrected right reach."""
    targets, approach = requests(6, 3)
    right = reaching_bodies(bundle, targets, approach, "right", seed=0, correct=False)
    body = bundle.bodies.get(right.body_model)
    skin, _ = body_skinner(body)
    fp = np.concatenate([right.params[k] for k in SMPLX_POSE_KEYS], axis=1).reshape(-1, 55, 3)
    rot = rotations.axis_angle_to_matrix(torch.as_tensor(fp, dtype=torch.float32))
    transl = torch.as_tensor(right.params["transl"], dtype=torch.float32)
    betas = torch.zeros(len(rot), 10)
    tg = torch.as_tensor(right.targets, dtype=torch.float32)
    dirs = torch.as_tensor(right.requested_direction, dtype=torch.float32)
    perm = torch.as_tensor(smplx_mirror_permutation())

    def mirror(r: torch.Tensor) -> torch.Tensor:
        return r[:, perm] * M[:, None] * M[None, :]

    out_r = correct_reach(skin, rot, transl, betas, tg, dirs, "right")
    out_l = correct_reach(skin, mirror(rot), transl * M, betas, tg * M, dirs * M, "left")
    torch.testing.assert_close(out_l, mirror(out_r), atol=2e-5, rtol=0)
    assert not torch.allclose(out_r, rot, atol=1e-3)  # it did correct something


def test_gender_and_betas_are_selectable(bundle):
    targets = np.array([[0.3, 0.2, 1.0], [-0.5, 0.4, 0.7]])  # middle heights any body reaches
    approach = np.array([[0.8, -0.5, -0.2], [0.0, 1.0, 0.3]])
    betas = np.linspace(-1.0, 1.0, 10)
    a = reaching_bodies(bundle, targets, approach, "left", gender="female", betas=betas, seed=1)
    assert a.body_model == "standin-smplx-female" and a.gender == "female"
    np.testing.assert_array_equal(a.params["betas"], np.tile(betas, (2, 1)))
    assert a.wrist_error_m.mean() < 0.05
    with pytest.raises(CoreError) as e:
        reaching_bodies(bundle, targets, approach, "left", gender="robot")
    assert e.value.field == "gender"


def test_bad_requests_name_their_field(bundle):
    with pytest.raises(CoreError) as e:
        reaching_bodies(bundle, [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], "right")
    assert e.value.code == "vertical_approach"
    with pytest.raises(CoreError) as e:
        reaching_bodies(bundle, [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], "right")
    assert e.value.field == "approach_direction"
    with pytest.raises(CoreError) as e:
        reaching_bodies(bundle, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], "right", betas=[1.0, 2.0])
    assert e.value.field == "betas"
