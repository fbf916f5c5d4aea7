"""The stance step of the reach correction: its Jacobian against finite differences, and bodies that could not
stand made to stand without losing their reach."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from service.core.bodies.mass import JointMasses
from service.core.plausibility import regions_of
from service.core.reach.pipeline import REDRAW_WRIST_SLACK_M, body_skinner, reaching_bodies, vertex_masses_of
from service.core.reach.stance import STANCE, StanceProblem, sole_anchors, steady, support_edges
from service.core.rotations import axis_angle_to_matrix
from service.training.eval.creach import plausibility_columns
from tests.unit.reach.test_reaching_bodies import requests


def _state(res, dtype=torch.float64):
    from service.core.bodies.layout import SMPLX_POSE_KEYS

    fp = np.concatenate([res.params[k] for k in SMPLX_POSE_KEYS], axis=1).reshape(-1, 55, 3)
    return (axis_angle_to_matrix(torch.as_tensor(fp, dtype=dtype)), torch.as_tensor(res.params["transl"], dtype=dtype),
            torch.as_tensor(res.params["betas"], dtype=dtype))


def test_the_jacobian_is_the_residuals_derivative(bundle):
    targets, approach = requests(4, 7)
    res = reaching_bodies(bundle, targets, approach, "right", seed=1, stance=None)
    body = bundle.bodies.get(res.body_model)
    skin = copy.deepcopy(body_skinner(body)[0]).double()  # the cached skinner stays float32
    rot, transl, betas = _state(res)
    gender = torch.zeros(len(rot), dtype=torch.long)
    g_rot, pos, rest = skin.fk(rot, betas, gender)
    verts = skin.skin(g_rot, pos, rest, betas, gender) + transl[:, None]
    masses = JointMasses.of(vertex_masses_of(body).double(), skin.weights, skin.rest_vertices(betas, gender), rest)
    regions = regions_of(body)
    soles = sole_anchors(verts, transl, g_rot, pos, skin.weights, (regions.legs["left"], regions.legs["right"]))
    edges = torch.as_tensor(support_edges(verts.numpy()))
    cfg = STANCE.__class__(margin_m=0.5)  # every body short of the margin: the balance rows are all active
    problem = StanceProblem(skin, masses, rot, transl, betas, gender, edges, soles,
                            torch.as_tensor(targets, dtype=torch.float64) + 0.05,
                            torch.as_tensor(res.requested_direction), "right", cfg)
    state = problem.apply(problem.initial(), 0.05 * torch.randn(len(rot), 3 * len(problem.joints) + 3,
                                                                generator=torch.Generator().manual_seed(0),
                                                                dtype=torch.float64))
    _, jac = problem.residuals(state)
    eps = 1e-6
    for col in torch.randperm(jac.shape[2], generator=torch.Generator().manual_seed(1))[:24]:
        step = torch.zeros(len(rot), jac.shape[2], dtype=torch.float64)
        step[:, col] = eps
        r_plus, _ = problem.residuals(problem.apply(state, step))
        r_minus, _ = problem.residuals(problem.apply(state, -step))
        fd = (r_plus - r_minus) / (2 * eps)
        torch.testing.assert_close(jac[:, :, col], fd, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("hand", ["right", "left"])
def test_unsteady_bodies_are_made_to_stand_and_still_reach(bundle, hand):
    targets, approach = requests(48, 5)
    before = reaching_bodies(bundle, targets, approach, hand, seed=2, stance=None)
    after = reaching_bodies(bundle, targets, approach, hand, seed=2)
    was, now = plausibility_columns(before.plausibility), plausibility_columns(after.plausibility)
    unsteady = np.nan_to_num(was["margin_cm"], nan=-np.inf) < 100 * STANCE.margin_m
    assert unsteady.sum() >= 8 and (~was["balanced"]).sum() >= 8  # the network's bodies need it
    assert now["balanced"].mean() >= 0.9 and now["balanced"][~was["balanced"]].mean() >= 0.8
    assert now["both_legs"].mean() >= was["both_legs"].mean()
    # the reach is kept: wrist and arm direction no worse on average, the lowest vertex on the floor
    assert after.wrist_error_m.mean() <= before.wrist_error_m.mean() + 0.005
    assert after.direction_error_deg.mean() <= before.direction_error_deg.mean() + 0.5
    assert np.abs(after.lowest_z_m).max() < 1e-6
    # bodies already standing well inside their base of support are not touched
    steady_ids = np.flatnonzero(~unsteady)
    assert len(steady_ids) >= 4
    np.testing.assert_array_equal(after.params["body_pose"][steady_ids], before.params["body_pose"][steady_ids])


def test_steady_returns_balanced_bodies_unchanged(bundle):
    res = reaching_bodies(bundle, [[0.3, 0.0, 1.0]], [[0.0, -0.94, 0.34]], "right", seed=0, stance=None)
    body = bundle.bodies.get(res.body_model)
    skin, _ = body_skinner(body)
    rot, transl, betas = _state(res, torch.float32)
    regions = regions_of(body)
    out_rot, out_t = steady(skin, vertex_masses_of(body), (regions.legs["left"], regions.legs["right"]), rot, transl,
                            betas, torch.zeros(1, dtype=torch.long), torch.as_tensor(res.targets, dtype=torch.float32),
                            torch.as_tensor(res.requested_direction, dtype=torch.float32), "right",
                            STANCE.__class__(margin_m=-1.0))  # every body counts as steady
    assert out_rot is rot and out_t is transl


def test_bodies_still_unbalanced_are_drawn_again(bundle):
    rng = np.random.default_rng(11)
    n = 160
    targets = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(0.05, 0.35, n)], 1)
    az = rng.uniform(0, 2 * np.pi, n)
    el = np.radians(rng.uniform(20, 70, n))
    approach = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    once = reaching_bodies(bundle, targets, approach, "left", seed=3, redraws=0)
    again = reaching_bodies(bundle, targets, approach, "left", seed=3)
    was, now = plausibility_columns(once.plausibility), plausibility_columns(again.plausibility)
    assert (~was["balanced"]).sum() >= 4  # low targets: the network folds some bodies past what the stance mends
    # balanced bodies are kept as drawn; an unbalanced one is replaced only by a balanced draw
    kept = was["balanced"]
    np.testing.assert_array_equal(again.params["body_pose"][kept], once.params["body_pose"][kept])
    changed = np.flatnonzero(np.abs(again.params["body_pose"] - once.params["body_pose"]).max(1) > 0)
    assert len(changed) >= 1 and now["balanced"][changed].all()
    assert now["balanced"].sum() > was["balanced"].sum()
    assert (again.wrist_error_m[changed] <= once.wrist_error_m[changed] + REDRAW_WRIST_SLACK_M).all()
    assert np.abs(again.lowest_z_m).max() < 1e-6
