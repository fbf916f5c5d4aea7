"""Whole-body optimisation and pipeline: subset skinning, hand matching, receptacle push-out, translate-back,
candidate ranking, and (with checkpoints) the fast profile end to end."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from service.core.bodies.hands import hand_on_body
from service.core.bodies.joints import ARM_CHAIN
from service.core.bodies.layout import SMPLX_PARAMS
from service.core.bodies.subset import SubsetSmplx
from service.core.errors import ModelUnavailable
from service.core.geometry.distance_field import ReceptacleDistanceField
from service.core.geometry.sdf import MeshSDF
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle, unwrap_axis_angle
from service.core.wholebody.arm import arm_translation, translate_hand
from service.core.wholebody.contact import CONTACT, ContactStage
from service.core.wholebody.guides import rank_candidates
from service.core.wholebody.hand_chain import HandChain
from service.core.wholebody.hand_fit import hand_fit
from service.core.wholebody.hand_snap import CONTACT_FINAL_SNAP, CONTACT_PRE_SNAP, snap_hand
from service.core.wholebody.index_sets import BodyIndexSets
from service.core.wholebody.objective import _graph, penetration_terms
from service.core.wholebody.optimise import OptimisationInput, optimise, stopper
from service.core.wholebody.pipeline import scene_meshes, synthesize_wholebody
from service.core.wholebody.poser import Poser
from service.core.wholebody.profiles import PROFILES, get_profile
from service.core.wholebody.scene_data import index_sets
from service.core.wholebody.surface import ObjectSurface
from service.procedural import scenes

BODY = "standin-smplx-neutral"


def standing(bundle, n: int = 1) -> dict[str, np.ndarray]:
    """Rest-pose bodies turned z-up, facing −y, feet on the floor at the origin."""
    body = bundle.bodies.get(BODY)
    p = {"global_orient": np.tile([np.pi / 2, 0.0, 0.0], (n, 1)), "body_pose": np.zeros((n, 63)),
         "transl": np.zeros((n, 3))}
    with torch.no_grad():
        v = body(**p).vertices
    p["transl"][:, 2] = -v[..., 2].min(1).values.numpy()
    return p


def sets_for(bundle, side: str) -> BodyIndexSets:
    """The service's index sets of the stand-in body (with its masses, legs and head)."""
    return index_sets(bundle, BODY, side)


def guide_from_pose(bundle, params: dict, side: str) -> np.ndarray:
    """World vertices of the MANO hand that lies on the body's ``side`` hand for ``params``."""
    body = bundle.bodies.get(BODY)
    hand = bundle.bodies.get(f"standin-mano-{side}")
    mano = hand_on_body(body, hand, params, bundle.bodies.annotations(BODY))
    with torch.no_grad():
        return hand(**mano).vertices.numpy()


def test_subset_skinning_equals_smplx(bundle):
    body = bundle.bodies.get(BODY)
    g = torch.Generator().manual_seed(0)
    p = {k: 0.4 * torch.randn(3, n, generator=g) for k, n in
         (("global_orient", 3), ("body_pose", 63), ("left_hand_pose", 45), ("right_hand_pose", 45),
          ("jaw_pose", 3), ("transl", 3))}
    betas = torch.randn(3, 10, generator=g)
    ref = body(betas=betas, **p)
    idx = np.arange(0, ref.vertices.shape[1], 7)
    v, j = SubsetSmplx(body, idx, betas=betas)(**p)
    assert torch.allclose(v, ref.vertices[:, idx], atol=1e-5)
    assert torch.allclose(j, ref.joints[:, :55], atol=1e-5)


@pytest.mark.parametrize("side", ["right", "left"])
def test_hand_reaches_the_guide(bundle, side):
    body = bundle.bodies.get(BODY)
    start = standing(bundle)
    target = {k: v.copy() for k, v in start.items()}
    shoulder, elbow = (17, 19) if side == "right" else (16, 18)
    sign = 1.0 if side == "right" else -1.0
    target["body_pose"][0, 3 * (shoulder - 1) + 2] = -0.9 * sign  # arm down in front
    target["body_pose"][0, 3 * (elbow - 1) + 1] = -0.7 * sign
    guide = guide_from_pose(bundle, target, side)
    sets = sets_for(bundle, side)
    before = np.linalg.norm(guide_from_pose(bundle, start, side) - guide, axis=-1).mean()
    inp = OptimisationInput(params=start, prior_body_pose=start["body_pose"], guide_vertices=guide,
                               object_centre=guide.mean(1), horizontal_directions=np.array([[0.0, -1.0, 0.0]]),
                               side=side)
    res = optimise(body, sets, inp, None, PROFILES["fast"].capped(150))
    after = np.linalg.norm(guide_from_pose(bundle, res.params, side) - guide, axis=-1).mean()
    assert before > 0.05
    assert after < 0.003, f"hand still {after * 1000:.1f} mm from the guide"
    assert abs(_lowest_z(body, res.params)) < 0.02


def _lowest_z(body, params: dict) -> float:
    with torch.no_grad():
        verts = body(**{k: torch.as_tensor(v, dtype=torch.float32) for k, v in params.items()}).vertices
    return float(verts[..., 2].min())


def test_fast_profile_keeps_the_body_on_the_floor_under_a_high_guide(bundle):
    """The published objective (|lowest z| weighed 1, against 20 for the hand) lets a body rise to a guide above its
    reach; the fast profile holds the lowest vertex on the floor and reaches with the pose instead."""
    from dataclasses import replace

    body = bundle.bodies.get(BODY)
    start = standing(bundle)
    guide = guide_from_pose(bundle, start, "right")
    guide[..., 2] += 0.6  # the rest-pose (T-pose) hand, 60 cm higher: the arm raised and the hand turned
    inp = OptimisationInput(params=start, prior_body_pose=start["body_pose"], guide_vertices=guide,
                               object_centre=guide.mean(1), horizontal_directions=np.array([[0.0, -1.0, 0.0]]),
                               side="right")
    fast = PROFILES["fast"].capped(150)
    floating = optimise(body, sets_for(bundle, "right"), inp, None, replace(fast, floored=False, balance=False))
    floored = optimise(body, sets_for(bundle, "right"), inp, None, fast)
    assert _lowest_z(body, floating.params) > 0.03
    assert abs(_lowest_z(body, floored.params)) < 0.005
    reach = np.linalg.norm(guide_from_pose(bundle, floored.params, "right") - guide, axis=-1).mean()
    assert reach < 0.03, f"hand {reach * 1000:.1f} mm from the guide"


def test_body_pushed_out_of_a_wall(bundle):
    body = bundle.bodies.get(BODY)
    start = standing(bundle)
    with torch.no_grad():
        v0 = body(**{k: torch.as_tensor(v, dtype=torch.float32) for k, v in start.items()}).vertices[0].numpy()
    # a thick wall whose face cuts 6 cm into the body's front (the body faces −y)
    front = v0[:, 1].min()
    wall = scenes.box((2.0, 0.3, 2.4), (0.0, front + 0.06 - 0.15, 1.2))
    grid = ReceptacleDistanceField(wall)
    exact = MeshSDF(wall.vertices, wall.faces)
    guide = guide_from_pose(bundle, start, "right")
    guide[..., 1] += 0.10  # the guide a little behind, out of the wall
    inp = OptimisationInput(params=start, prior_body_pose=start["body_pose"], guide_vertices=guide,
                               object_centre=guide.mean(1), horizontal_directions=np.array([[0.0, 1.0, 0.0]]),
                               side="right")
    res = optimise(body, sets_for(bundle, "right"), inp, grid,
                      PROFILES["fast"].capped(120))
    with torch.no_grad():
        v1 = body(**{k: torch.as_tensor(v, dtype=torch.float32) for k, v in res.params.items()}).vertices[0].numpy()
    pen0 = (exact.signed_distance(v0) < -0.001).mean()
    pen1 = (exact.signed_distance(v1) < -0.001).mean()
    assert pen0 > 0.05
    assert pen1 < 0.2 * pen0, f"penetration {pen0:.3f} -> {pen1:.3f}"


def test_translate_back_is_decided_per_sample(bundle):
    body = bundle.bodies.get(BODY)
    start = standing(bundle, 2)
    start["transl"][1, 0] += 3.0  # sample 1 stands far to the side
    low_box = scenes.box((1.0, 1.0, 1.0), (0.0, 0.0, 0.5))  # sample 0 stands inside it
    grid = ReceptacleDistanceField(low_box)
    guide = np.stack([guide_from_pose(bundle, {k: v[i:i + 1] for k, v in start.items()}, "right")[0]
                      for i in range(2)])
    hor = np.array([[0.0, -1.0, 0.0], [0.0, -1.0, 0.0]])
    inp = OptimisationInput(params=start, prior_body_pose=start["body_pose"], guide_vertices=guide,
                               object_centre=np.array([[0.0, 0.0, 0.2]] * 2), horizontal_directions=hor,
                               side="right")
    res = optimise(body, sets_for(bundle, "right"), inp, grid, PROFILES["fast"].capped(1))
    assert res.translated_back.tolist() == [True, False]
    moved = res.params["transl"][:, 1] - start["transl"][:, 1]
    assert moved[0] < -0.9 and abs(moved[1]) < 0.1


def test_a_body_starting_inside_furniture_steps_out_by_the_least_that_frees_it(bundle):
    from service.core.wholebody.optimise import STEP_OUT_INSIDE, STEP_OUT_M, step_out

    body = bundle.bodies.get(BODY)
    start = standing(bundle, 2)
    start["transl"][1, 0] += 3.0  # sample 1 stands far to the side
    sets = sets_for(bundle, "right")
    poser = Poser(body, sets, np.zeros((2, 10)), np.zeros((2, 10)), True)
    params = {k: torch.as_tensor(v, dtype=body.dtype) for k, v in start.items()}
    with torch.no_grad():
        y = poser(params)["simplified"][0, :, 1].numpy()
    # a 10 cm wall, 1 m high, through sample 0's trunk and legs
    wall = scenes.box((1.0, 0.1, 1.0), (0.0, float(y.min() + y.max()) / 2, 0.5))
    grid = ReceptacleDistanceField(wall, resolution=0.02)
    hor = torch.tensor([[0.0, -1.0, 0.0], [0.0, -1.0, 0.0]], dtype=body.dtype)

    def inside_share(transl: torch.Tensor) -> np.ndarray:  # the oracle: trimesh's inside test of the wall
        with torch.no_grad():
            v = poser({**params, "transl": transl})["simplified"].double().numpy()
        return np.array([wall.contains(x).mean() for x in v])

    assert inside_share(params["transl"])[0] > 2 * STEP_OUT_INSIDE  # it starts well inside
    moved, reported = step_out(poser, grid, params, hor, np.array([True, False]))
    shift = (params["transl"] - moved)[:, 1].numpy()
    np.testing.assert_allclose(reported, shift, atol=1e-6)
    assert shift[1] == 0.0 and np.abs(np.asarray(STEP_OUT_M) - shift[0]).min() < 1e-6
    assert inside_share(moved)[0] <= STEP_OUT_INSIDE
    less = torch.as_tensor(params["transl"])
    less[0, 1] -= max(s for s in STEP_OUT_M if s < shift[0] - 1e-6)
    assert inside_share(less)[0] > STEP_OUT_INSIDE  # the next shorter step would have left it in the wall


def test_keep_stage2_returns_the_contact_stages_input(bundle):
    """``keep_stage2`` returns the bodies stages 1 and 2 end with (those of the same run without the contact stage);
    the contact stage then moves only the grasping arm's shoulder, elbow and wrist and that hand's fingers."""
    from dataclasses import replace

    body = bundle.bodies.get(BODY)
    start = standing(bundle)
    guide = guide_from_pose(bundle, start, "right")
    box = trimesh.creation.box((0.12, 0.12, 0.05))
    box.apply_translation(guide[0].mean(0) - np.array([0.0, 0.0, 0.03]))  # under the palm (T-pose: palm down)
    box = box.subdivide().subdivide()
    surf = ObjectSurface(box.vertices, box.faces, ReceptacleDistanceField(box, resolution=0.003, band=0.04))
    sets = sets_for(bundle, "right")
    inp = OptimisationInput(params=start, prior_body_pose=start["body_pose"], guide_vertices=guide,
                            object_centre=guide.mean(1), horizontal_directions=np.array([[0.0, -1.0, 0.0]]),
                            side="right")
    fast = PROFILES["fast"].capped(20)
    staged = optimise(body, sets, inp, None, fast, object_field=surf, keep_stage2=True)
    plain = optimise(body, sets, inp, None, replace(fast, contact_iterations=0))
    assert plain.stage2_params is None and staged.iterations["contact"] == 20
    assert staged.stage2_params.keys() == plain.params.keys()
    for k, v in plain.params.items():
        np.testing.assert_allclose(staged.stage2_params[k], v, rtol=0, atol=1e-9, err_msg=k)
    moved = {k for k, v in staged.params.items() if not np.allclose(v, staged.stage2_params[k], rtol=0, atol=1e-9)}
    assert moved == {"body_pose", "right_hand_pose"}, moved
    joints = np.abs(staged.params["body_pose"] - staged.stage2_params["body_pose"]).reshape(21, 3).max(1)
    arm = [j - 1 for j in ARM_CHAIN["right"][1:]]
    assert joints[arm].max() > 1e-4 and np.delete(joints, arm).max() <= 1e-9


def test_disconnected_parts_are_pulled_back():
    # vertex 2 penetrates and cuts {3, 4} off the larger outside part {0, 1, 5, 6}
    adjacency = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [0, 5], [5, 6]])
    edges = _graph(adjacency, 7)
    sd = torch.tensor([[0.5, 0.5, -0.01, 0.3, 0.4, 0.5, 0.5]], requires_grad=True)
    loss = penetration_terms(sd, edges)
    loss.sum().backward()
    g = sd.grad[0]
    assert g[2] < 0  # the penetrating vertex is pushed out (its distance should grow)
    assert g[3] > 0 and g[4] > 0  # the cut-off part is pulled towards the surface
    assert g[0] == 0 and g[5] == 0  # the main part is left alone


def test_candidate_ranking():
    touching = np.array([False, True, True, True, True])
    inside = np.array([0, 5, 0, 0, 0])
    pen = np.array([0.0, 0.0, 0.2, 0.9, 4.0])
    err = np.array([1.0, 1.0, 9.0, 3.0, 0.5])
    # touching first, then fewest receptacle vertices, then penetration by whole percent, then direction error
    assert rank_candidates(touching, inside, pen, err).tolist() == [3, 2, 4, 1, 0]


def thin_wall(thickness: float = 0.002) -> trimesh.Trimesh:
    """A 2 mm wall (a wine glass's or a mug's is 2.5–5 mm), finely tessellated like the eval objects."""
    wall = trimesh.creation.box((0.06, thickness, 0.06))
    return wall.subdivide().subdivide().subdivide()


def test_object_surface_is_exact_across_a_thin_wall():
    wall = thin_wall()
    exact = MeshSDF(wall.vertices, wall.faces)
    surf = ObjectSurface(wall.vertices, wall.faces, ReceptacleDistanceField(wall, resolution=0.003, band=0.02))
    g = np.random.default_rng(1)
    p = np.c_[g.uniform(-0.02, 0.02, 400), g.uniform(-0.004, 0.004, 400), g.uniform(-0.02, 0.02, 400)]
    x = torch.as_tensor(p, dtype=torch.float32).requires_grad_(True)
    d = surf(x)
    (grad,) = torch.autograd.grad(d.sum(), x)
    ref = exact.signed_distance(p)
    assert np.abs(d.detach().numpy() - ref).max() < 2e-6  # both faces of the wall, inside and out
    assert np.allclose(grad.norm(dim=-1).numpy(), 1.0, atol=1e-4)
    # the wall's grid cannot resolve it (3 mm cells): the reason the contact stage uses this instead
    grid = ReceptacleDistanceField(wall, resolution=0.003, band=0.02).signed_distance(p)
    assert np.abs(grid - ref).max() > 5e-4
    # points that moved are looked up again on the next call, and stay exact
    looked = surf.lookups
    p2 = p + np.array([0.0, 0.0015, 0.0])
    assert np.abs(surf(torch.as_tensor(p2, dtype=torch.float32)).numpy() - exact.signed_distance(p2)).max() < 2e-6
    assert surf.lookups > looked
    # calibrated to a reference (the measuring distances), values follow it at those points
    surf.reference = lambda q: exact.signed_distance(q) + 1e-4
    surf.calibrate(torch.as_tensor(p2, dtype=torch.float32))
    assert np.allclose(surf(torch.as_tensor(p2, dtype=torch.float32)).numpy(), exact.signed_distance(p2) + 1e-4,
                       atol=2e-6)
    assert surf.fresh().lookups == 0


def test_axis_angle_continuation_keeps_the_branch():
    ref = torch.tensor([[0.0, 0.0, 3.5]])  # more than π: matrix_to_axis_angle returns the other branch
    aa = matrix_to_axis_angle(axis_angle_to_matrix(ref + 0.01))
    assert aa.norm() < np.pi
    assert torch.allclose(unwrap_axis_angle(aa, ref), ref + 0.01, atol=1e-5)


@pytest.mark.parametrize("side", ["right", "left"])
def test_hand_chain_jacobian_matches_finite_differences(bundle, side):
    body = bundle.bodies.get(BODY)
    sets = sets_for(bundle, side)
    g = torch.Generator().manual_seed(3)
    p = {k: 0.3 * torch.randn(2, n, generator=g, dtype=torch.float64) for k, n in
         (("global_orient", 3), ("body_pose", 63), (f"{side}_hand_pose", 45), ("transl", 3))}
    model = SubsetSmplx(body, sets.hand, batch=2).double()
    chain = HandChain(model, side)
    state = chain.pose(p, side)
    assert torch.allclose(state["vertices"], model(**p)[0], atol=1e-12)
    u = torch.randn(2, len(sets.hand), 3, generator=g, dtype=torch.float64)
    rows = torch.arange(0, len(sets.hand), 7)
    jac = chain.jacobian(state, u[:, rows], rows)  # [2, R, 3K]
    hand_key = f"{side}_hand_pose"
    eps = 1e-6
    for col, joint in enumerate(chain.joints):
        for axis in range(3):
            q = {k: v.clone() for k, v in p.items()}
            key, slot = (("body_pose", joint - 1) if col < 3 else (hand_key, col - 3))
            aa = q[key].reshape(2, -1, 3)
            delta = torch.zeros(3, dtype=torch.float64)
            delta[axis] = eps
            aa[:, slot] = matrix_to_axis_angle(axis_angle_to_matrix(aa[:, slot]) @ axis_angle_to_matrix(delta))
            num = ((chain.pose(q, side)["vertices"] - state["vertices"])[:, rows] * u[:, rows]).sum(-1) / eps
            assert torch.allclose(num, jac[..., 3 * col + axis], atol=1e-5), (joint, axis)


@pytest.mark.parametrize("side", ["right", "left"])
def test_hand_fit_reaches_a_guide_the_hand_can_take_in_a_few_iterations(bundle, side):
    body = bundle.bodies.get(BODY)
    sets = sets_for(bundle, side)
    g = torch.Generator().manual_seed(5)
    start = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in standing(bundle, 2).items()}
    start.update(right_hand_pose=torch.zeros(2, 45), left_hand_pose=torch.zeros(2, 45))
    target = {k: v.clone() for k, v in start.items()}
    _, sh, el, wr = ARM_CHAIN[side]
    bp = target["body_pose"].reshape(2, 21, 3)
    for j in (sh, el, wr):
        bp[:, j - 1] += 0.3 * torch.randn(2, 3, generator=g)
    target[f"{side}_hand_pose"] = 0.4 * torch.rand(2, 45, generator=g)
    model = SubsetSmplx(body, sets.hand, batch=2)
    with torch.no_grad():
        guide = model(**target)[0]
        before = (model(**start)[0] - guide).norm(dim=-1).mean(1)
    fitted, iterations = hand_fit(model, side, start, guide, sets.emphasis, hand_weight=2000.0, emphasis_factor=50.0,
                                  arm_weights=(1e-6, 1e-6, 1e-6), iterations=20, done_m=0.0002)
    with torch.no_grad():
        rms = (model(**fitted)[0] - guide).pow(2).sum(-1).mean(1).sqrt()
    assert bool((before > 0.03).all())
    assert bool((rms < 0.0002).all()), f"RMS {rms.tolist()} m after {iterations} iterations"
    assert iterations <= 15  # (Adam takes 100 or more for the same fit)
    other = "left" if side == "right" else "right"
    assert torch.equal(fitted[f"{other}_hand_pose"], start[f"{other}_hand_pose"])
    untouched = [j for j in range(21) if j + 1 not in (sh, el, wr)]
    assert torch.equal(fitted["body_pose"].reshape(2, 21, 3)[:, untouched],
                       start["body_pose"].reshape(2, 21, 3)[:, untouched])


def test_hand_fit_holds_the_arm_by_its_weights(bundle):
    """With the guide where the hand already is, nothing moves; the arm weights hold the shoulder against a guide
    that asks it to move (the stiffer, the less it turns)."""
    body = bundle.bodies.get(BODY)
    sets = sets_for(bundle, "right")
    start = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in standing(bundle, 1).items()}
    start["right_hand_pose"] = torch.zeros(1, 45)
    model = SubsetSmplx(body, sets.hand, batch=1)
    target = {k: v.clone() for k, v in start.items()}
    target["body_pose"].reshape(1, 21, 3)[:, 16] += torch.tensor([0.0, 0.0, -0.4])  # the right shoulder
    with torch.no_grad():
        here, there = model(**start)[0], model(**target)[0]
    kw = dict(hand_weight=2000.0, emphasis_factor=50.0, iterations=20, done_m=0.0002)
    same, _ = hand_fit(model, "right", start, here, sets.emphasis, arm_weights=(1.0, 0.8, 0.6), **kw)
    assert torch.allclose(same["body_pose"], start["body_pose"], atol=1e-6)
    turned = []
    for w in (1e-3, 1e6):
        out, _ = hand_fit(model, "right", start, there, sets.emphasis, arm_weights=(w, w, w), **kw)
        turned.append(float((out["body_pose"] - start["body_pose"]).reshape(1, 21, 3)[0, 16].norm()))
    assert turned[1] < 0.5 * turned[0]


@pytest.mark.parametrize("solver", ["gauss_newton", "adam"])
def test_both_stage2_solvers_bring_the_hand_onto_its_guide(bundle, solver):
    body = bundle.bodies.get(BODY)
    start = standing(bundle)
    target = {k: v.copy() for k, v in start.items()}
    target["body_pose"][0, 3 * 18 + 2] = -0.4  # the right elbow, a little
    guide = guide_from_pose(bundle, target, "right")
    sets = sets_for(bundle, "right")
    inp = OptimisationInput(params=start, prior_body_pose=start["body_pose"], guide_vertices=guide,
                            object_centre=guide.mean(1), horizontal_directions=np.array([[0.0, -1.0, 0.0]]),
                            side="right")
    prof = replace(PROFILES["fast"], stage2_solver=solver, stage1_iterations=5, min_iterations=5)
    res = optimise(body, sets, inp, None, prof)
    before = np.linalg.norm(guide_from_pose(bundle, start, "right") - guide, axis=-1).mean()
    after = np.linalg.norm(guide_from_pose(bundle, res.params, "right") - guide, axis=-1).mean()
    # Adam's few steps of the fast profile end within millimetres, by their own stop; Gauss–Newton converges
    assert before > 0.03 and after < (0.0005 if solver == "gauss_newton" else 0.003), \
        f"{solver}: hand {before * 1000:.1f} -> {after * 1000:.1f} mm from the guide"
    assert res.iterations["stage2"] <= (20 if solver == "gauss_newton" else 200)


def _pressed_palm(bundle):
    """A standing body's right hand with four fingers pressed up to 5 mm into a box: (poser, sets, parameters,
    hand vertices, box)."""
    body = bundle.bodies.get(BODY)
    start = standing(bundle)
    sets = index_sets(bundle, BODY, "right")
    with torch.no_grad():
        hand = body(**{k: torch.as_tensor(v, dtype=torch.float32) for k, v in start.items()}).vertices[0, sets.hand]
    hand = hand.numpy()
    under = np.zeros(len(hand), dtype=bool)
    under[sets.contact] = True
    pads = hand[under & np.isin(sets.finger, [0, 1, 2, 3])]  # palm side of index to little finger (T-pose: down)
    top = np.percentile(pads[:, 2], 10) + 0.002
    lo, hi = pads.min(0), pads.max(0)
    hi[0] = min(hi[0], hand[sets.finger == 4, 0].min() - 0.002)  # not under the thumb (it hangs lower)
    box = trimesh.creation.box((hi[0] - lo[0], hi[1] - lo[1] + 0.01, 0.05))
    box.apply_translation([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, top - 0.025])
    box = box.subdivide().subdivide().subdivide()
    poser = Poser(body, sets, np.zeros((1, 10)), np.zeros((1, 10)), True)
    params = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in start.items()}
    for k, size in SMPLX_PARAMS.items():
        params.setdefault(k, torch.zeros(1, size))
    params.pop("betas")
    params.pop("expression")
    return poser, sets, params, hand, box


def _pull_cost(stage: ContactStage, params: dict) -> float:
    """The stage's own cost of ``params`` as its pulling steps see it (no clean-up weights)."""
    c = stage.config
    th = stage.theta(params)
    d = stage.distances(stage.chain.pose(stage.with_theta(params, th), "right")["vertices"])
    return float(stage.residuals(d, stage.pulled(d, False), c.pen_margin_mm, th, c.w_pen)[2][0])


def test_contact_stage_settles_a_pressed_palm_on_the_object(bundle):
    """Four fingers pressed up to 5 mm into a box come mostly out and keep lying on it (the thumb, which touches
    nothing, closes on the box meanwhile: the hand moves)."""
    from dataclasses import replace

    poser, sets, params, hand, box = _pressed_palm(bundle)
    surf = ObjectSurface(box.vertices, box.faces, ReceptacleDistanceField(box, resolution=0.003, band=0.04))
    exact = MeshSDF(box.vertices, box.faces)
    n_before = int((exact.signed_distance(hand) <= -0.001).sum())
    assert n_before > 30
    iterations = PROFILES["fast"].contact_iterations
    # the default, and the Levenberg–Marquardt steps on the pressed hand itself (no snap before them)
    for cfg in (CONTACT, replace(CONTACT, pre_snap=None)):
        out, iters = ContactStage(poser, sets, "right", surf.fresh(), config=cfg).run(params, iterations)
        with torch.no_grad():
            after = poser.hand(out)[0].numpy()
        sd = exact.signed_distance(after)
        assert int((sd <= -0.001).sum()) <= n_before // 4, f"{int((sd <= -0.001).sum())} vertices deeper than 1 mm"
        assert int((sd <= 0.001).sum()) >= 40  # still lying on it
        assert np.linalg.norm(after - hand, axis=1).mean() < 0.03
        assert iters == iterations
    # the pulling steps alone (no snaps, no clean-up): by the last one before the clean-up the stage's own cost is
    # under half of what the first step leaves
    steps = replace(CONTACT, pre_snap=None, snap=None, cleanup=0)
    costs = []
    for n in (1, iterations - CONTACT.cleanup):
        stage = ContactStage(poser, sets, "right", surf.fresh(), config=steps)
        costs.append(_pull_cost(stage, stage.run(params, n)[0]))
    assert costs[1] < 0.5 * costs[0], costs


def test_contact_stage_step_keeps_only_what_lowers_the_cost(bundle):
    """ContactStage's parts: theta/with_theta round-trip, the pulled vertices lie on the palm side, and each
    Levenberg–Marquardt step either lowers the cost of its residuals or leaves the pose as it was."""
    poser, sets, params, _, box = _pressed_palm(bundle)
    surf = ObjectSurface(box.vertices, box.faces, ReceptacleDistanceField(box, resolution=0.003, band=0.04))
    stage = ContactStage(poser, sets, "right", surf)
    theta = stage.theta(params)
    assert theta.shape == (1, 18, 3)
    assert all(torch.equal(v, params[k]) for k, v in stage.with_theta(params, theta).items())
    stage.hold(theta)
    state = stage.chain.pose(params, "right")
    dist = stage.distances(state["vertices"])
    pull = stage.pulled(dist, False)
    assert pull.sum() > 0 and not pull[0, ~stage.palm_side].any()
    c = stage.config
    lam = torch.full((1,), c.damping)
    cost = stage.residuals(dist, pull, c.pen_margin_mm, theta, c.w_pen)[2]
    first = cost
    for _ in range(5):
        theta_new, state, dist, lam = stage.step(params, theta, state, dist, lam, pull, c.pen_margin_mm, c.w_pen)
        new = stage.residuals(dist, pull, c.pen_margin_mm, theta_new, c.w_pen)[2]
        assert new <= cost and (new < cost or torch.equal(theta_new, theta))
        theta, cost = theta_new, new
    assert cost < first


def test_contact_stage_frees_fingers_locked_in_a_thin_plate(bundle):
    """Curled fingertips through a 3 mm plate: their vertices are inside on both faces, the pushes cancel and no
    local step brings them out (the stage without its snaps leaves them there); the default stage frees them and
    keeps the fingers on the plate. Asserted as the guarantees, not as one machine's vertex counts: the locked
    fingers come out, at most 0.25 % of the hand stays deeper than 1 mm, and more vertices touch than when locked."""
    from dataclasses import replace

    body = bundle.bodies.get(BODY)
    start = standing(bundle)
    curl = np.zeros((15, 3))
    curl[:12, 2] = 0.35  # index to ring, every joint: the tips go down (T-pose, palm down)
    start["right_hand_pose"] = curl.reshape(1, 45)
    sets = index_sets(bundle, BODY, "right")
    params = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in start.items()}
    for k, size in SMPLX_PARAMS.items():
        params.setdefault(k, torch.zeros(1, size))
    params.pop("betas")
    params.pop("expression")
    poser = Poser(body, sets, np.zeros((1, 10)), np.zeros((1, 10)), True)
    with torch.no_grad():
        hand = poser.hand(params)[0].numpy()
    fingers = hand[np.isin(sets.finger, [0, 1, 2, 3])]
    low = fingers[fingers[:, 2] < np.percentile(fingers[:, 2], 15)]
    lo, hi = low.min(0), low.max(0)
    plate = trimesh.creation.box((hi[0] - lo[0] + 0.02, hi[1] - lo[1] + 0.02, 0.003))
    plate.apply_translation([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + 0.004])
    plate = plate.subdivide().subdivide().subdivide()
    exact = MeshSDF(plate.vertices, plate.faces)
    grid = ReceptacleDistanceField(plate, resolution=0.003, band=0.04)
    sd0 = exact.signed_distance(hand)
    locked = [k for k in range(4) if ((sd0 <= -0.001) & (sets.finger == k)).sum() >= 3]  # fingers through it
    assert len(locked) >= 2
    deep, touching, deep_locked = {}, {}, {}
    for name, cfg in (("kept", replace(CONTACT, snap=None, pre_snap=None)), ("default", CONTACT)):
        surf = ObjectSurface(plate.vertices, plate.faces, grid, metric=exact.signed_distance)
        out, _ = ContactStage(poser, sets, "right", surf, config=cfg).run(params, PROFILES["fast"].contact_iterations)
        with torch.no_grad():
            sd = exact.signed_distance(poser.hand(out)[0].numpy())
        deep[name], touching[name] = int((sd <= -0.001).sum()), int((sd <= 0.001).sum())
        deep_locked[name] = int(((sd <= -0.001) & np.isin(sets.finger, locked)).sum())
    assert deep_locked["kept"] >= 5, deep_locked  # without the snaps they stay locked
    assert deep_locked["default"] <= 1, deep_locked
    assert deep["default"] <= max(1, len(hand) // 400), deep
    assert touching["default"] > touching["kept"], touching


def _curled_hand(bundle):
    """A standing body's right hand with index to ring slightly curled: (subset model, parameters, sets, vertices)."""
    body = bundle.bodies.get(BODY)
    sets = index_sets(bundle, BODY, "right")
    params = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in standing(bundle).items()}
    for k, size in SMPLX_PARAMS.items():
        params.setdefault(k, torch.zeros(1, size))
    params.pop("betas")
    params.pop("expression")
    curl = torch.zeros(15, 3)
    curl[:12, 2] = 0.3
    params["right_hand_pose"] = curl.reshape(1, 45)
    model = SubsetSmplx(body, sets.hand, batch=1)
    with torch.no_grad():
        hand = model(**params)[0][0].numpy()
    return model, params, sets, hand


def _surface(mesh: trimesh.Trimesh) -> tuple[ObjectSurface, MeshSDF]:
    exact = MeshSDF(mesh.vertices, mesh.faces)
    grid = ReceptacleDistanceField(mesh, resolution=0.003, band=0.04)
    return ObjectSurface(mesh.vertices, mesh.faces, grid, metric=exact.signed_distance), exact


def test_snap_keeps_a_hand_that_touches_nothing(bundle):
    """With nothing within reach every candidate scores the same; the snap then keeps the pose (the first
    candidate, the most open scale, would open every finger by half and shift the hand)."""
    from dataclasses import replace

    model, params, sets, hand = _curled_hand(bundle)
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    box.apply_translation(hand.mean(0) + np.array([0.0, 0.0, -0.3]))
    surf, _ = _surface(box)
    out = snap_hand(model, params, sets, "right", surf, CONTACT_FINAL_SNAP)
    for key in ("right_hand_pose", "body_pose"):
        assert torch.equal(out[key], params[key]), key
    moved = snap_hand(model, params, sets, "right", surf, replace(CONTACT_FINAL_SNAP, prefer_still=False))
    assert float((moved["right_hand_pose"] - params["right_hand_pose"]).abs().max()) > 0.1


def test_snap_moves_a_hand_out_along_the_object_normal(bundle):
    """A wall 2 mm into the index finger's outer side: neither finger curls nor shifts along the palm direction
    take it out; the whole hand moved along the wall's normal does, and the finger keeps lying on the wall."""
    from dataclasses import replace

    model, params, sets, hand = _curled_hand(bundle)
    index, middle = hand[sets.finger == 0], hand[sets.finger == 1]
    side = float(np.sign(index[:, 1].mean() - middle[:, 1].mean()))  # from the middle finger towards the index
    edge = index[:, 1].max() if side > 0 else index[:, 1].min()
    x0, x1 = index[:, 0].min(), index[:, 0].max()
    wall = trimesh.creation.box((x1 - x0, 0.03, 0.06))
    wall.apply_translation([(x0 + x1) / 2, edge + side * (0.015 - 0.002), index[:, 2].mean()])
    wall = wall.subdivide().subdivide().subdivide()
    counts = {}
    for name, normal in (("without", ()), ("with", (1.0, 2.0, 4.0))):
        surf, exact = _surface(wall)
        out = snap_hand(model, params, sets, "right", surf, replace(CONTACT_PRE_SNAP, normal_mm=normal))
        with torch.no_grad():
            sd = exact.signed_distance(model(**out)[0][0].numpy())
        counts[name] = int((sd <= -0.001).sum()), int((sd <= 0.001).sum())
    sd0 = exact.signed_distance(hand)
    assert int((sd0 <= -0.001).sum()) >= 10
    assert counts["without"][0] >= 5, counts  # stuck
    assert counts["with"][0] <= 2 and counts["with"][1] >= 25, counts


def test_snap_metric_is_the_metrics_distance_near_the_surface(bundle):
    """The snap's distances equal the metrics' own within 4 mm of the object (every score threshold), and beyond
    that keep the sign, capped at 5 mm."""
    from service.core.grasp.object import prepare_object
    from service.core.wholebody.scene_data import object_grid, snap_metric

    mug = scenes.sample_scene().object  # thin walls, a handle: where an inside test on a grid would go wrong
    gobj, _ = prepare_object(bundle, mug)
    fn = snap_metric(gobj, object_grid(bundle, mug))
    rng = np.random.default_rng(0)
    surface, _ = trimesh.sample.sample_surface(mug, 3000, seed=1)
    points = surface + rng.uniform(-0.012, 0.012, surface.shape)
    exact = gobj.signed_distance(points, max_distance=0.005)
    fast = fn(points)
    near = np.abs(exact) < 0.004
    assert near.sum() > 500 and (~near).sum() > 500
    np.testing.assert_allclose(fast[near], exact[near])
    assert np.mean(np.sign(fast[~near]) == np.sign(exact[~near])) > 0.99
    np.testing.assert_allclose(np.abs(fast[~near]), np.abs(exact[~near]))


def test_hand_translation_through_the_arm(bundle):
    """The shoulder, elbow and wrist steps of ``arm_translation`` move the hand by the asked translation without
    turning it (to first order: 2 mm within 0.05 mm)."""
    body = bundle.bodies.get(BODY)
    sets = index_sets(bundle, BODY, "left")
    p = standing(bundle, 2)
    p["body_pose"] = np.random.default_rng(3).normal(0.0, 0.2, (2, 63))
    p["body_pose"][:, 3 * (18 - 1) + 1] = [1.2, 0.8]  # the left elbow bent (along a straight arm no turn moves it)
    params = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in p.items()}
    model = SubsetSmplx(body, sets.hand, batch=2)
    t = torch.tensor([[0.002, 0.0, -0.001], [0.0, -0.0015, 0.0012]])
    moved = translate_hand(params, "left", arm_translation(model, params, "left"), t)
    with torch.no_grad():
        before, after = model(**params)[0], model(**moved)[0]
    assert (after - before - t[:, None]).norm(dim=-1).max() < 5e-5
    assert (after - before).norm(dim=-1).min() > 1e-3  # it did move


def test_profiles():
    fast, paper = PROFILES["fast"], PROFILES["paper"]
    assert (paper.lr, paper.stage1_iterations, paper.stage2_iterations, paper.subset) == (0.01, 800, 700, False)
    assert fast.subset and fast.early_stop and fast.stage1_iterations <= 300 and fast.stage2_iterations <= 200
    assert fast.capped(5).stage1_iterations == 5
    assert fast.floored and not paper.floored
    assert (fast.stage2_solver, paper.stage2_solver) == ("gauss_newton", "adam")  # the published stage 2 stays
    with pytest.raises(Exception, match="profile"):
        get_profile("slowest")
    assert get_profile(fast) is fast


@pytest.mark.slow
@pytest.mark.parametrize("side", ["right", "left"])
def test_fast_profile_stands_and_touches(bundle, side):
    scene = scenes.sample_scene()
    try:
        res = synthesize_wholebody(bundle, scene.object, scene.receptacle, side, num_samples=1, seed=0)
    except ModelUnavailable:
        pytest.skip("no cgrasp/refinenet/creach checkpoints in this checkout")
    s = res.samples[0]
    stages = [s.timings[f"optimisation_{k}_ms"] for k in ("stage1", "stage2", "contact")]
    assert all(t > 0 for t in stages) and sum(stages) <= s.timings["optimisation_ms"]
    assert abs(s.metrics["lowest_vertex_z_m"]) < 0.01
    assert s.metrics["touching"]
    assert s.metrics["body_receptacle_penetration_pct"] < 2.0
    assert s.metrics["grasping_arm_through_receptacle"] is False and s.metrics["free_arm_through_receptacle"] is False
    d = s.as_dict()
    assert d["smplx"]["body_model"] == BODY and d["mano"]["side"] == side
    # the returned parameters, posed again with the smplx library, give the same body
    parts = dict(scene_meshes(bundle, d, scene.object, scene.receptacle))
    assert isinstance(parts["body"], trimesh.Trimesh)
    assert np.abs(np.asarray(parts["body"].vertices) - s.body_vertices).max() < 1e-4


def test_stopper_stops_on_a_plateau_not_on_a_rise():
    """A loss that rose between checks is still moving (the demo's stage 1 stopped mid-swing at 50 iterations)."""
    prof = get_profile("fast")
    every, start = prof.check_every, prof.min_iterations

    def first_stop(losses: list[float]) -> int | None:
        check = stopper(prof)
        for k, value in enumerate(losses):
            it = (k + 1) * every - 1
            if check(it, torch.tensor([value])):
                return it + 1
        return None

    checks_before = start // every
    assert first_stop([10.0] * (checks_before - 1) + [1.2, 1.2325, 0.5, 0.5]) == (checks_before + 3) * every
    assert first_stop([10.0] * (checks_before - 1) + [1.0, 1.0 - 5e-4]) == (checks_before + 1) * every
    assert first_stop([10.0] * (checks_before - 1) + [1.0, 0.9, 0.8]) is None


def test_receptacle_distance_of_the_metrics_counts_what_the_exact_one_counts():
    """The penetration figure's signed distance takes the grid's sign away from the surface and the exact test in
    the band: on points all over a non-watertight shelf unit it counts the same vertices as penetrating (≤ −1 mm) as
    the exact signed distance, and inside the band it is the exact value."""
    from service.core.metrics import PENETRATION_THRESHOLD_M
    from service.core.wholebody.pipeline import receptacle_signed_distance

    shelf = scenes.shelf_unit()
    exact = MeshSDF(shelf.vertices, shelf.faces)
    grid = ReceptacleDistanceField(shelf)
    rng = np.random.default_rng(0)
    lo, hi = shelf.bounds[0] - 0.1, shelf.bounds[1] + 0.1
    pts = rng.uniform(lo, hi, size=(4000, 3))
    near, _ = trimesh.sample.sample_surface(shelf, 2000, seed=1)
    pts = np.concatenate([pts, near + rng.normal(scale=0.006, size=near.shape)])
    ours = receptacle_signed_distance(pts, exact, grid)
    ref = exact.signed_distance(pts, max_distance=0.01)
    assert (ref <= -PENETRATION_THRESHOLD_M).sum() > 100  # the points do go into the panels
    assert np.array_equal(ours <= -PENETRATION_THRESHOLD_M, ref <= -PENETRATION_THRESHOLD_M)
    band = np.abs(grid.signed_distance(pts)) <= 0.015
    assert band.sum() > 1000
    inside = band & (ref < 0)
    np.testing.assert_allclose(ours[inside], ref[inside], atol=1e-12)


def test_object_surface_gradient_is_autograd_s_and_the_distance_the_exact_one():
    """The surface's compiled values and gradients: distances are the exact signed distance within its reach, the
    gradient is what autograd of the surface gives, and it points along growing distance (finite differences)."""
    torus = trimesh.creation.torus(0.05, 0.015)
    surf = ObjectSurface(torus.vertices, torus.faces, ReceptacleDistanceField(torus, resolution=0.003, band=0.04))
    rng = np.random.default_rng(2)
    on, _ = trimesh.sample.sample_surface(torus, 500, seed=3)
    pts = on + rng.normal(scale=0.002, size=on.shape)
    d, g = surf.fresh().distance_gradient(pts)
    exact = MeshSDF(torus.vertices, torus.faces, exact=True).signed_distance(pts)
    near = np.abs(exact) < 0.005  # within its reach (farther points read the grid)
    assert near.mean() > 0.9
    err = np.abs(d - exact)[near]
    assert err.max() < 1e-6 and np.mean(err < 1e-9) > 0.98  # a few candidate sets miss the nearest face by < 1 µm
    x = torch.as_tensor(pts).requires_grad_(True)
    (gt,) = torch.autograd.grad(surf.fresh()(x).sum(), x)
    np.testing.assert_allclose(gt.numpy(), g, atol=1e-12)
    step = 1e-5
    fd = (surf.fresh().distance_gradient(pts + step * g)[0] - d) / step
    assert np.median(np.abs(fd - 1.0)) < 1e-3
