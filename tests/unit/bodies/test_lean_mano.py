"""The lean MANO forward (service/core/bodies/lean_mano.py) against the ``smplx`` MANO forward it replaces."""

from __future__ import annotations

import pytest
import torch

from service.core.bodies import assets as A
from service.core.bodies.kinematics import depth_levels
from service.core.bodies.lean_mano import SkinnedHand
from service.core.bodies.models import ManoHand
from tests.helpers.hands import lean_hand


@pytest.fixture(scope="module")
def hands() -> dict[str, ManoHand]:
    return {s: ManoHand(A.find(f"standin-mano-{s}")) for s in ("right", "left")}


def _params(b: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, 3, generator=g), 0.6 * torch.randn(b, 45, generator=g),
            0.2 * torch.randn(b, 3, generator=g))


def _smplx(model, go, hp, tr) -> torch.Tensor:
    return model(global_orient=go, hand_pose=hp, transl=tr, betas=torch.zeros(len(go), 10)).vertices


def test_mano_levels_are_root_then_three_finger_levels(hands):
    levels = depth_levels(hands["right"].model.parents.tolist())
    assert [len(lvl) for lvl in levels] == [1, 5, 5, 5]
    lean = SkinnedHand(hands["right"].model)
    assert lean.gathers == [None, None, None]  # MANO's levels line up: slices, no gathers


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("batch", [1, 5])
def test_lean_forward_matches_smplx(hands, side, batch):
    model = hands[side].model
    go, hp, tr = _params(batch, seed=batch)
    with torch.no_grad():
        ref = _smplx(model, go, hp, tr)
        out = SkinnedHand(model)(go, hp, tr)
    torch.testing.assert_close(out, ref, atol=2e-6, rtol=0)


def test_lean_forward_with_pose_blend_shapes_matches_smplx(hands):
    model, lean = lean_hand(hands["right"].model, correctives=True, seed=3)
    assert lean.posedirs.numel()
    go, hp, tr = _params(4, seed=7)
    with torch.no_grad():
        torch.testing.assert_close(lean(go, hp, tr), _smplx(model, go, hp, tr), atol=2e-6, rtol=0)


def test_lean_gradients_match_smplx_and_stay_finite_at_zero_pose(hands):
    model = hands["right"].model
    lean = SkinnedHand(model)
    weights = torch.linspace(-1.0, 1.0, 3)
    for go, hp, tr in (_params(2, seed=11), (torch.zeros(2, 3), torch.zeros(2, 45), torch.zeros(2, 3))):
        grads = []
        for fwd in (lambda *x: _smplx(model, *x), lean):
            x = [t.clone().requires_grad_(True) for t in (go, hp, tr)]
            (fwd(*x) * weights).sum().backward()
            grads.append([t.grad for t in x])
        for a, b in zip(*grads, strict=True):
            assert torch.isfinite(b).all()
            torch.testing.assert_close(b, a, atol=1e-3, rtol=1e-4)


def test_depth_levels_order_each_level_by_its_parents():
    # 0 → (1, 2); 1 → 3; 2 → (4, 5); 4 → 6: level 2 lists 1's child before 2's
    levels = depth_levels([-1, 0, 0, 1, 2, 2, 4])
    assert levels == [[0], [1, 2], [3, 4, 5], [6]]


def test_lean_forward_on_an_uneven_tree_matches_a_joint_by_joint_chain():
    from types import SimpleNamespace

    from service.core.rotations import axis_angle_to_matrix

    parents = [-1, 0, 0, 1, 2, 2, 4]  # level 2 needs a gather of level 1
    g = torch.Generator().manual_seed(5)
    nv, nj = 40, len(parents)
    w = torch.rand(nv, nj, generator=g)
    model = SimpleNamespace(v_template=torch.randn(nv, 3, generator=g), J_regressor=torch.rand(nj, nv, generator=g)
                            / nv, lbs_weights=w / w.sum(1, keepdim=True), parents=torch.tensor(parents),
                            posedirs=torch.zeros(9 * (nj - 1), 3 * nv))
    lean = SkinnedHand(model)
    assert lean.gathers[0] is None and lean.gathers[1] is not None
    go, hp, tr = torch.randn(2, 3, generator=g), torch.randn(2, 3 * (nj - 1), generator=g), torch.randn(2, 3)
    rot = axis_angle_to_matrix(torch.cat([go, hp], 1).reshape(2, nj, 3))
    j = model.J_regressor @ model.v_template
    glob, pos = [rot[:, 0]], [j[0].expand(2, 3)]
    for k in range(1, nj):
        p = parents[k]
        glob.append(glob[p] @ rot[:, k])
        pos.append(pos[p] + glob[p] @ (j[k] - j[p]))
    ref = sum(model.lbs_weights[:, k, None] * ((glob[k][:, None] @ (model.v_template - j[k])[..., None])[..., 0]
                                              + pos[k][:, None]) for k in range(nj)) + tr[:, None]
    with torch.no_grad():
        torch.testing.assert_close(lean(go, hp, tr), ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("correctives", [False, True])
def test_forward_from_rotation_matrices_is_the_axis_angle_forward(hands, correctives):
    """RefineNet's iterations skin from the 6D's matrices: the same vertices as from the matching axis-angles."""
    from service.core import rotations

    _, lean = lean_hand(hands["right"].model, correctives=correctives, seed=5)
    go, hp, tr = _params(3, seed=12)
    rot = rotations.axis_angle_to_matrix(torch.cat([go, hp], 1).reshape(3, 16, 3))
    with torch.no_grad():
        torch.testing.assert_close(lean.from_rotations(rot, tr), lean(go, hp, tr), atol=2e-6, rtol=0)


@pytest.mark.parametrize("correctives", [False, True])
def test_posed_gives_the_smplx_vertices_and_joints(hands, correctives):
    model, lean = lean_hand(hands["right"].model, correctives=correctives, seed=5)
    go, hp, tr = _params(3, seed=9)
    with torch.no_grad():
        ref = model(global_orient=go, hand_pose=hp, transl=tr, betas=torch.zeros(3, 10))
        vertices, joints = lean.posed(go, hp, tr)
    torch.testing.assert_close(vertices, ref.vertices, atol=2e-6, rtol=0)
    torch.testing.assert_close(joints, ref.joints[:, :16], atol=2e-6, rtol=0)
