"""Arms through the furniture: a T-posed body's arm through a thin panel is found, the other arm and a body away
from the panel are clear, and the grid spares the exact test far from it; at the shelf unit, samples whose arm
crosses, at the start or after the optimisation, take spare directions whose arms are clear."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from service.core.geometry.sdf import MeshSDF
from service.core.wholebody.arm_crossing import ARM_BONES, arms_through, bone_points
from tests.unit.wholebody.test_wholebody import BODY, standing


def _joints(bundle, params: dict, body_model: str = BODY) -> np.ndarray:
    with torch.no_grad():
        return bundle.bodies.get(body_model)(**{k: torch.as_tensor(v, dtype=torch.float32)
                                                for k, v in params.items()}).joints.double().numpy()


def _panel_across_left_forearm(bundle) -> tuple[np.ndarray, np.ndarray]:
    """A 2 cm panel (x thickness) standing across the rest body's left forearm, halfway from elbow to wrist."""
    j = _joints(bundle, standing(bundle))[0]
    _, elbow, wrist, _ = ARM_BONES["left"]
    x = 0.5 * (j[elbow, 0] + j[wrist, 0])
    panel = trimesh.creation.box((0.02, 0.6, 1.0))
    panel.apply_translation((x, j[wrist, 1], j[wrist, 2]))
    return panel.vertices, panel.faces


def test_an_arm_through_a_thin_panel_is_found(bundle):
    inside = MeshSDF(*_panel_across_left_forearm(bundle)).contains
    joints = _joints(bundle, standing(bundle))
    assert arms_through(joints, "left", inside).tolist() == [True]
    assert arms_through(joints, "right", inside).tolist() == [False]
    moved = standing(bundle)
    moved["transl"][:, 1] += 1.0  # a metre behind the panel
    assert arms_through(_joints(bundle, moved), "left", inside).tolist() == [False]


def test_the_grid_decides_the_points_away_from_the_surface(bundle):
    sdf = MeshSDF(*_panel_across_left_forearm(bundle))
    far = standing(bundle)
    far["transl"][:, 1] += 1.0
    asked: list[int] = []

    def inside(points: np.ndarray) -> np.ndarray:
        asked.append(len(points))
        return sdf.contains(points)

    assert arms_through(_joints(bundle, far), "left", inside, sdf.signed_distance).tolist() == [False]
    assert asked == []  # a metre away: the grid alone clears the arm
    near = _joints(bundle, standing(bundle))
    assert arms_through(near, "left", inside, sdf.signed_distance).tolist() == [True]
    assert 0 < asked[0] < len(bone_points(near, "left")[0])  # only the points near the panel tested exactly

    def thick(points: np.ndarray) -> np.ndarray:  # a slab 20 cm thick around the panel: the grid alone says inside
        return np.abs(points[:, 0] - float(near[0, ARM_BONES["left"][1:3], 0].mean())) - 0.10

    def never_inside(points: np.ndarray) -> np.ndarray:
        return np.zeros(len(points), dtype=bool)

    assert arms_through(near, "left", never_inside, thick).tolist() == [True]  # the grid's deep points decide


@pytest.mark.slow
def test_a_start_arm_through_the_shelf_takes_another_direction(bundle):
    """On the shelf unit's 0.90 m board, where most directions send the forearm through the board's front edge, the
    samples whose CReach start arm crosses take a spare direction whose start arm does not, by the exact inside
    test; the others keep their guide and body."""
    from service.core.wholebody.guides import CANDIDATES_PER_SAMPLE
    from service.core.wholebody.pipeline import WholeBodyRun
    from service.core.wholebody.scene_data import exact_scene_sdf
    from service.training.eval.wholebody import spots

    spot = next(s for s in spots(12, 0) if s.name == "shelf_0.90")
    run = WholeBodyRun(bundle, spot.object, spot.hand)
    dirs, hor, _ = run.reaching_field(spot.receptacle, (), 4, 0)
    before = run.ranked_guides(dirs, hor, 0, CANDIDATES_PER_SAMPLE, True)
    start_before = run.start_bodies(before, "neutral", None, 0)
    guides, start = run.arm_clear_guides(dirs, hor, 0, CANDIDATES_PER_SAMPLE, True, "neutral", None)

    exact = exact_scene_sdf(bundle, run.scene.scene).contains  # the oracle: no grid, every bone point tested
    crossed = arms_through(_joints(bundle, start_before.params, start.body_model), spot.hand, exact)
    assert crossed.any()  # the spot is one where arms cross
    now = arms_through(_joints(bundle, start.params, start.body_model), spot.hand, exact)
    redrawn = np.array([bool(i.get("redrawn")) for i in guides.info])
    assert run.redraw_stats == {"arm_through_redrawn": int(redrawn.sum()),
                                "arm_through_kept": int(crossed.sum() - redrawn.sum())}
    assert redrawn.any() and not now[redrawn].any()
    assert not (redrawn & ~crossed).any()  # only crossing samples are redrawn
    for i in np.flatnonzero(~redrawn):
        assert guides.mano[i] == before.mano[i]
        np.testing.assert_array_equal(start.params["transl"][i], start_before.params["transl"][i])
    assert not np.allclose(guides.directions[redrawn], dirs[redrawn])


def _bodies(n: int, offset: float, stage2: bool):
    from service.core.wholebody.guides import Guides
    from service.core.wholebody.optimise import OptimisationResult
    from service.core.wholebody.pipeline import OptimisedBodies

    rows = np.arange(n, dtype=float) + offset
    params = {"transl": np.stack([rows] * 3, 1), "body_pose": np.tile(rows[:, None], (1, 63))}
    res = OptimisationResult(params=params, objective=rows.copy(), translated_back=rows > offset + 1,
                             final_loss=-rows, stepped_out_m=0.1 * rows,
                             stage2_params={k: v + 0.5 for k, v in params.items()} if stage2 else None)
    guides = Guides(mano=[{"transl": [r] * 3} for r in rows], vertices=np.tile(rows[:, None, None], (1, 4, 3)),
                    faces=np.zeros((2, 3), dtype=np.int64), directions=np.stack([rows] * 3, 1),
                    horizontal=np.stack([rows] * 3, 1), info=[{"candidate": int(r)} for r in rows])
    return OptimisedBodies(guides=guides, body_model="standin-smplx-neutral", gender="neutral", optimisation=res,
                           body=None, sets=None)


@pytest.mark.parametrize("stage2", [False, True])
def test_bodies_replaced_take_the_other_rows_and_leave_the_rest(stage2):
    mine, theirs = _bodies(4, 0.0, stage2), _bodies(2, 100.0, stage2)
    out = mine.replaced(np.array([1, 3]), theirs, np.array([1, 0]))
    res = out.optimisation
    np.testing.assert_array_equal(res.objective, [0.0, 101.0, 2.0, 100.0])
    np.testing.assert_array_equal(res.params["transl"][:, 0], [0.0, 101.0, 2.0, 100.0])
    np.testing.assert_allclose(res.stepped_out_m, [0.0, 10.1, 0.2, 10.0])
    assert res.translated_back.tolist() == [False, False, True, False]  # row 3 was True
    assert [i.get("redrawn", False) for i in out.guides.info] == [False, True, False, True]
    np.testing.assert_array_equal(out.guides.directions[:, 0], [0.0, 101.0, 2.0, 100.0])
    if stage2:
        np.testing.assert_array_equal(res.stage2_params["transl"][:, 0], [0.5, 101.5, 2.5, 100.5])
    else:
        assert res.stage2_params is None
    np.testing.assert_array_equal(mine.optimisation.objective, [0.0, 1.0, 2.0, 3.0])  # the original is untouched
    kept = out.take(np.array([3, 0]))
    np.testing.assert_array_equal(kept.optimisation.final_loss, [-100.0, 0.0])
    assert [g["transl"][0] for g in kept.guides.mano] == [100.0, 0.0]


@pytest.mark.slow
def test_a_body_whose_arm_ends_through_the_shelf_is_optimised_again_from_a_clear_direction(bundle):
    """Bodies handed to ``arm_clear_bodies`` with their grasping arms through the 0.90 m board (here: CReach's start
    bodies, as if optimised) are replaced by bodies optimised from spare directions where those end clear, by the
    exact inside test; the clear ones are kept as they were."""
    from service.core.wholebody.guides import CANDIDATES_PER_SAMPLE
    from service.core.wholebody.optimise import OptimisationResult
    from service.core.wholebody.pipeline import OptimisedBodies, WholeBodyRun
    from service.core.wholebody.profiles import get_profile
    from service.core.wholebody.scene_data import exact_scene_sdf
    from service.training.eval.wholebody import spots

    spot = next(s for s in spots(12, 0) if s.name == "shelf_0.90")
    run = WholeBodyRun(bundle, spot.object, spot.hand)
    dirs, hor, _ = run.reaching_field(spot.receptacle, (), 4, 0)
    guides = run.ranked_guides(dirs, hor, 0, CANDIDATES_PER_SAMPLE, True)
    start = run.start_bodies(guides, "neutral", None, 0)
    n = len(guides.mano)
    res = OptimisationResult(params=start.params, objective=np.zeros(n), translated_back=np.zeros(n, dtype=bool),
                             final_loss=np.zeros(n), stepped_out_m=np.zeros(n))
    bodies = OptimisedBodies(guides=guides, body_model=start.body_model, gender=start.gender, optimisation=res,
                             body=bundle.bodies.get(start.body_model), sets=None)
    exact = exact_scene_sdf(bundle, run.scene.scene).contains
    crossed = arms_through(_joints(bundle, start.params, start.body_model), spot.hand, exact)
    assert crossed.any()

    out = run.arm_clear_bodies(bodies, "neutral", None, get_profile("fast"), 0, CANDIDATES_PER_SAMPLE, True)
    now = arms_through(_joints(bundle, out.optimisation.params, start.body_model), spot.hand, exact)
    redrawn = np.array([bool(i.get("redrawn")) for i in out.guides.info])
    assert run.redraw_stats["arm_through_freed"] == redrawn.sum() > 0
    assert run.redraw_stats["arm_through_optimised_again"] <= crossed.sum()
    assert not now[redrawn].any() and not (redrawn & ~crossed).any()
    for i in np.flatnonzero(~redrawn):
        np.testing.assert_array_equal(out.optimisation.params["body_pose"][i], start.params["body_pose"][i])
