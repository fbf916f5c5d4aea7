"""The compiled skinning and stage-1 objective against their torch references: the same vertices, terms and
gradients, and the same kind of result from the optimisation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import ConvexHull

from service.core.bodies.layout import full_pose
from service.core.bodies.subset import SubsetSmplx
from service.core.geometry.distance_field import ReceptacleDistanceField
from service.core.wholebody.balance import StandingTerms
from service.core.wholebody.compiled_stage1 import TERMS, convex_hull, cut_off, stage1_problem, terms_and_gradient
from service.core.wholebody.objective import Stage1Terms, _cut_off, _graph, posture_vector, stage1_weights
from service.core.wholebody.optimise import OptimisationInput, optimise
from service.core.wholebody.poser import Poser
from service.core.wholebody.profiles import PROFILES
from service.core.wholebody.scene_data import convex_hull as receptacle_hull
from tests.unit.wholebody.test_wholebody import BODY, guide_from_pose, sets_for, standing

POSE_KEYS = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "transl")


def _random_pose(n: int, seed: int, dtype=torch.float64) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sizes = {"global_orient": 3, "body_pose": 63, "left_hand_pose": 45, "right_hand_pose": 45, "jaw_pose": 3,
             "transl": 3}
    return {k: (0.4 * torch.randn(n, sizes[k], generator=g, dtype=dtype)).requires_grad_(True) for k in POSE_KEYS}


def test_compiled_subset_skinning_and_its_gradient_equal_torch_s(bundle):
    body = bundle.bodies.get(BODY)
    idx = np.arange(0, 10475, 5)
    betas = torch.randn(3, 10, generator=torch.Generator().manual_seed(1))
    out = {}
    for compiled in (True, False):
        model = SubsetSmplx(body, idx, betas=betas, compiled=compiled).double()
        p = _random_pose(3, 2)
        v, j = model(**p)
        w = torch.Generator().manual_seed(3)
        ((v * torch.randn(v.shape, generator=w, dtype=v.dtype)).sum()
         + (j * torch.randn(j.shape, generator=w, dtype=j.dtype)).sum()).backward()
        out[compiled] = (v.detach(), j.detach(), {k: p[k].grad for k in POSE_KEYS})
    (v1, j1, g1), (v0, j0, g0) = out[True], out[False]
    assert torch.allclose(v1, v0, atol=1e-10) and torch.allclose(j1, j0, atol=1e-10)
    for k in POSE_KEYS:
        assert torch.allclose(g1[k], g0[k], atol=1e-8 * float(g0[k].abs().max()) + 1e-12), k


def test_convex_hull_is_scipy_s():
    rng = np.random.default_rng(0)
    for m in (3, 4, 10, 60, 200):
        for _ in range(10):
            xy = rng.normal(size=(m, 2)) * rng.uniform(0.01, 0.3)
            ours = convex_hull(xy)
            ref = ConvexHull(xy).vertices
            assert sorted(ours.tolist()) == sorted(ref.tolist())
            # counter-clockwise, as scipy's
            a = xy[ours]
            assert 0.5 * np.sum(a[:, 0] * np.roll(a[:, 1], -1) - np.roll(a[:, 0], -1) * a[:, 1]) > 0
    line = np.stack([np.linspace(0, 1, 7), np.linspace(0, 2, 7)], 1)
    assert len(convex_hull(line)) < 3  # collinear: no hull (scipy raises)


def test_cut_off_is_the_graph_search_s(bundle):
    sets = sets_for(bundle, "right")
    edges = _graph(sets.adjacency, len(sets.simplified))
    p = len(sets.simplified)
    src, dst = edges
    order = np.argsort(src, kind="stable")
    ptr = np.concatenate([[0], np.cumsum(np.bincount(src, minlength=p))])
    to = dst[order]
    rng = np.random.default_rng(4)
    found = 0
    for _ in range(60):
        bad = np.zeros(p, dtype=bool)
        for s in rng.choice(p, rng.integers(1, 6), replace=False):  # grown patches cut limbs off
            frontier = {int(s)}
            for _ in range(rng.integers(2, 12)):
                frontier |= {int(u) for v in frontier for u in to[ptr[v]:ptr[v + 1]]}
            bad[list(frontier)] = True
        out = np.empty(p, dtype=np.int64)
        ours = np.sort(out[:cut_off(bad, ptr, to, out)])
        ref = np.sort(_cut_off(bad, edges))
        assert ours.tolist() == ref.tolist()
        found += len(ref) > 0
    assert found >= 5  # the patches did cut some parts off


def _batch(bundle, n: int, seed: int, side: str = "right"):
    """Perturbed standing bodies against a tall box, with guides, a gaze target and the box's grid and planes."""
    body = bundle.bodies.get(BODY)
    sets = sets_for(bundle, side)
    start = standing(bundle, n)
    rng = np.random.default_rng(seed)
    start["body_pose"] += 0.25 * rng.normal(size=start["body_pose"].shape)
    start["global_orient"] += 0.1 * rng.normal(size=(n, 3))
    start["transl"] += np.array([0.0, 0.0, 0.02]) + 0.05 * rng.normal(size=(n, 3))
    target = {k: v.copy() for k, v in start.items()}
    target["body_pose"] += 0.2 * rng.normal(size=start["body_pose"].shape)
    guide = guide_from_pose(bundle, target, side)
    shelf = trimesh.creation.box(extents=(0.5, 0.4, 1.9))
    shelf.apply_translation([0.0, -0.3, 0.95])
    return body, sets, start, guide, shelf


@pytest.mark.parametrize("floored,balance", [(True, True), (False, True), (True, False)])
def test_compiled_objective_and_gradient_equal_the_torch_terms(bundle, floored, balance):
    body, sets, start, guide, shelf = _batch(bundle, 3, seed=int(floored) + 2 * int(balance))
    n = len(guide)
    field = ReceptacleDistanceField(shelf)
    planes = receptacle_hull(shelf)[1]
    poser = Poser(body, sets, np.zeros((n, 10)), np.zeros((n, 10)), subset=True)
    p = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in start.items()}
    for k in ("left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose", "reye_pose"):
        p[k] = torch.zeros(n, 45 if "hand" in k else 3)
    prior = p["body_pose"] + 0.1
    target = torch.as_tensor(guide.mean(1) + np.array([0.0, -0.1, 0.0]), dtype=torch.float32)
    with torch.no_grad():
        h0 = posture_vector(poser(p)["joints"]) @ torch.as_tensor(
            trimesh.transformations.rotation_matrix(0.2, [1, 0, 0])[:3, :3].T, dtype=torch.float32)
    guide_t = torch.as_tensor(guide, dtype=torch.float32)
    stand = StandingTerms(sets, target[:, 2], planes, torch.float32) if balance else None
    edges = _graph(sets.adjacency, len(sets.simplified))
    weights = stage1_weights(balance)
    ref = Stage1Terms(poser, field, edges, prior, guide_t, torch.as_tensor(sets.emphasis), target, h0, stand,
                      floored)
    for k in ("body_pose", "global_orient", "transl"):
        p[k].requires_grad_(True)
    terms = ref(p)
    assert terms["penetration"].max() > 0 and terms["hand"].min() > 0  # the terms are live
    if balance:
        assert terms["balance"].max() > 0 and terms["head"].max() > 0
    sum(weights[k] * v for k, v in terms.items()).sum().backward()

    problem = stage1_problem(poser.pos, edges, sets.emphasis, guide_t, target, prior, h0, weights, field, stand,
                             sets.support_leg, floored)
    pose = np.ascontiguousarray(full_pose(p, n, torch.float32).detach().double().numpy())
    tr = np.ascontiguousarray(p["transl"].detach().double().numpy())
    out_terms, grad = terms_and_gradient(poser.model, problem, pose, tr)
    for k, v in terms.items():
        np.testing.assert_allclose(out_terms[:, TERMS.index(k)], v.detach().numpy(), rtol=2e-4, atol=1e-7,
                                   err_msg=k)
    grads = {"global_orient": grad[:, :3], "body_pose": grad[:, 3:66], "transl": grad[:, 66:]}
    for k, g in grads.items():
        want = p[k].grad.numpy()
        assert np.abs(g - want).max() <= 1e-4 * np.abs(want).max() + 1e-6, k


@pytest.mark.parametrize("side", ["right", "left"])
def test_compiled_stage1_ends_where_the_torch_loop_does(bundle, side):
    body, sets, start, guide, shelf = _batch(bundle, 2, seed=7, side=side)
    field = ReceptacleDistanceField(shelf)
    planes = receptacle_hull(shelf)[1]
    inp = OptimisationInput(params=start, prior_body_pose=start["body_pose"], guide_vertices=guide,
                            object_centre=guide.mean(1), horizontal_directions=np.array([[0.0, 1.0, 0.0]] * 2),
                            side=side, receptacle_planes=planes)
    fast = replace(PROFILES["fast"], stage2_iterations=1, early_stop=False, stage1_iterations=120)
    res = {c: optimise(body, sets, inp, field, replace(fast, compiled=c)) for c in (True, False)}
    assert res[True].iterations["stage1"] == res[False].iterations["stage1"] == 120
    # the same objective from the same start: the same final loss and body, to float32 precision over 120 steps
    np.testing.assert_allclose(res[True].final_loss, res[False].final_loss, rtol=0.02)
    for k in ("body_pose", "global_orient", "transl"):
        assert np.abs(res[True].params[k] - res[False].params[k]).max() < 0.02, k
