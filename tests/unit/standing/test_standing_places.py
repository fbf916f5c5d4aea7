"""The ReachingField's standing-place stage on constructed scenes whose answers are known: a high shelf a short body
cannot reach and a tall one can, a direction across a deep table, the fallback, and the body's size."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.core.checksums import sha256_file
from service.core.errors import CoreError
from service.core.geometry.scene import ObstacleScene
from service.core.paths import REACH_ENVELOPE_PATH
from service.core.reaching_field import compute_reaching_field
from service.core.standing.body_reach import (
    KEPT,
    REASONS,
    direction_reach,
    envelope_of,
    for_body,
    reaching_field_for_body,
)
from service.core.standing.body_size import requested_size
from service.core.standing.occupancy import occupancy
from service.procedural import scenes


def betas(first: float) -> np.ndarray:
    b = np.zeros(10)
    b[0] = first
    return b


@pytest.fixture(scope="module")
def sizes(bundle):
    """A 1.5 m, the default (1.7 m) and a 1.9 m body (the neutral stand-in, first shape coefficient −2, 0, +2)."""
    return {"short": requested_size(bundle, betas=betas(-2.0)), "default": requested_size(bundle),
            "tall": requested_size(bundle, betas=betas(2.0))}


def high_shelf_parts():
    """A cup on a board 1.85 m up a wall (its centre near 1.9 m): the cup, the board and the wall."""
    wall = scenes.box((2.0, 0.05, 2.4), (0.0, 0.2, 1.2))
    board = scenes.box((0.6, 0.35, 0.02), (0.0, 0.0, 1.84))
    return scenes.place(scenes.cup(), 0.0, -0.05, 1.85), board, wall


def high_shelf():
    """The high shelf's cup and its scene."""
    cup, board, wall = high_shelf_parts()
    return cup, ObstacleScene.from_meshes([wall, board])


def test_body_sizes_follow_betas_and_height(bundle, sizes):
    assert sizes["short"].height_m == pytest.approx(1.49, abs=0.02)
    assert sizes["default"].height_m == pytest.approx(1.69, abs=0.02)
    assert sizes["tall"].height_m == pytest.approx(1.89, abs=0.02)
    assert sizes["short"].shoulder_m < sizes["default"].shoulder_m < sizes["tall"].shoulder_m
    assert sizes["default"].source == "default" and sizes["tall"].source == "betas"
    scaled = requested_size(bundle, height_m=1.5)
    assert scaled.height_m == 1.5 and scaled.source == "height"
    assert scaled.shoulder_m / 1.5 == pytest.approx(sizes["default"].shoulder_m / sizes["default"].height_m)
    with pytest.raises(CoreError):
        requested_size(bundle, betas=np.zeros(10), height_m=1.7)
    with pytest.raises(CoreError):
        requested_size(bundle, height_m=3.5)


def test_an_object_at_1_9_m_is_out_of_reach_for_a_1_5_m_body_but_not_for_a_1_9_m_one(bundle, sizes):
    obj, scene = high_shelf()
    field = compute_reaching_field(obj.vertices, scene, "right")
    env = envelope_of(bundle)
    short = direction_reach(field, scene, obj.vertices, sizes["short"], env)
    tall = direction_reach(field, scene, obj.vertices, sizes["tall"], env)
    too_high = REASONS.index("too_high_for_body")
    assert (short.reason == too_high).all(), "no direction lets a 1.5 m body's elbow get that high"
    kept = tall.reason == KEPT
    assert kept.sum() >= 5
    # steeply from above, even the tall body's elbow would have to be higher than it reaches
    assert (tall.reason[field.directions[:, 2] > 0.8] == too_high).all()
    tall_field = for_body(field, scene, obj.vertices, sizes["tall"], env)
    assert not tall_field.stats["body_reach_fallback"]
    assert tall_field.stats["dropped"]["too_high_for_body"] == int((tall.reason == too_high).sum())
    assert tall_field.stats["counts"]["body_reach"] == len(tall_field.directions) == int(kept.sum())
    assert tall_field.probabilities.sum() == pytest.approx(1.0)


def test_every_direction_too_high_falls_back_to_the_best_ones_and_says_so(bundle, sizes):
    obj, scene = high_shelf()
    field = compute_reaching_field(obj.vertices, scene, "right")
    out = for_body(field, scene, obj.vertices, sizes["short"], envelope_of(bundle))
    assert out.stats["body_reach_fallback"] is True
    assert out.stats["dropped"]["too_high_for_body"] == len(field.directions)
    assert "1.49 m body" in out.stats["body_reach_note"]
    assert 1 <= len(out.directions) <= 0.1 * len(field.directions) + 1
    assert out.probabilities.sum() == pytest.approx(1.0) and np.isfinite(out.probabilities).all()
    # the kept ones are the nearest to reachable: the arm from straight below (the lowest elbow)
    assert out.directions[:, 2].max() <= np.sort(field.directions[:, 2])[len(out.directions) - 1] + 1e-9
    assert out.stats["counts"]["wiggle_room"] == field.stats["counts"]["wiggle_room"]  # earlier counts unchanged


def test_a_direction_across_a_deep_table_is_too_far_from_its_standing_place(bundle, sizes):
    table = scenes.table(width=1.0, depth=1.6, height=0.75)  # front edge at y = −0.8
    scene = ObstacleScene.from_meshes([table])
    env = envelope_of(bundle)
    across = np.array([0.0, -np.cos(np.radians(45)), np.sin(np.radians(45))])  # towards the front edge, 45° up

    def reach_across(depth_m: float):
        obj = scenes.place(scenes.cup(), 0.0, -0.8 + depth_m, 0.75)
        field = compute_reaching_field(obj.vertices, scene, "right")
        i = int(np.argmin(np.linalg.norm(field.directions - across, axis=1)))
        assert np.linalg.norm(field.directions[i] - across) < 1e-6, "filters 1–4 keep the direction"
        reach = direction_reach(field, scene, obj.vertices, sizes["default"], env)
        return reach.reason[i], reach.share[i]

    reason, share = reach_across(0.05)  # at the edge: the body stands at the table
    assert reason == KEPT and share > 0.2
    reason, share = reach_across(0.45)  # 45 cm in: its hips would have to be over the table top
    assert reason == REASONS.index("too_far_for_body") and share < 0.05
    deep = reaching_field_for_body(bundle, scenes.place(scenes.cup(), 0.0, -0.35, 0.75).vertices, scene, "right",
                                   sizes["default"])
    assert deep.stats["dropped"]["too_far_for_body"] > 0 and not deep.stats["body_reach_fallback"]
    assert not (np.linalg.norm(deep.directions - across, axis=1) < 1e-6).any()


def test_nothing_is_dropped_in_open_space_within_the_arms_reach(bundle, sizes):
    empty = ObstacleScene.from_meshes([])
    obj = scenes.place(scenes.cup(), 0.0, 0.0, 0.9)
    field = compute_reaching_field(obj.vertices, empty, "right")
    reach = direction_reach(field, empty, obj.vertices, sizes["default"], envelope_of(bundle))
    assert (reach.reason == KEPT).all() and (reach.share == 1.0).all()
    out = for_body(field, empty, obj.vertices, sizes["default"], envelope_of(bundle))
    np.testing.assert_allclose(out.probabilities, field.probabilities, rtol=1e-9)


def test_a_floor_object_from_below_its_height_is_too_low_for_a_balanced_body(bundle, sizes):
    obj = scenes.place(scenes.cup(), 0.0, 0.0, 0.0)
    empty = ObstacleScene.from_meshes([])
    field = compute_reaching_field(obj.vertices, empty, "right")
    reach = direction_reach(field, empty, obj.vertices, sizes["default"], envelope_of(bundle))
    from_below = field.directions[:, 2] < -0.1  # the elbow under a 5 cm-high wrist, even with the wrist bent 30°
    assert from_below.any()
    assert (reach.reason[from_below] == REASONS.index("too_low_balanced")).all()
    assert (reach.reason[field.directions[:, 2] > 0.5] == KEPT).all()


def test_occupancy_sees_a_table_top_and_the_free_space_under_it():
    table = scenes.table(width=1.0, depth=0.7, height=0.75)
    scene = ObstacleScene.from_meshes([table])
    occ = occupancy(scene, np.array([0.0, 0.0, 0.8]), np.array([[0.0, -1.0, 0.0]]), 1.7, "right")
    per_sample = np.diff(occ.counts[0], axis=-1)  # [slab, bin, sample]
    r = occ.start_m + occ.step_m * np.arange(occ.samples)
    top = int(0.74 / (0.05 * 1.7))
    assert per_sample[top, 1][np.abs(r) < 0.3].all() and not per_sample[top, 1][np.abs(r) > 0.4].any()
    assert not per_sample[top - 3, 1][(r > -0.2) & (r < 0.2)].any(), "under the top, away from the legs, is free"


def test_left_hand_mirrors_the_lateral_bins():
    post = scenes.box((0.1, 0.1, 2.0), (0.3, -0.5, 1.0))  # to the right of a body approaching along −y
    scene = ObstacleScene.from_meshes([post])
    u = np.array([[0.0, -1.0, 0.0]])
    right = occupancy(scene, np.zeros(3), u, 1.7, "right").counts[0, :, :, -1]
    left = occupancy(scene, np.zeros(3), u, 1.7, "left").counts[0, :, :, -1]
    assert right.sum() > 0
    np.testing.assert_array_equal(right[:, ::-1], left)


def test_the_shipped_envelope_matches_its_card(bundle):
    card = json.loads(REACH_ENVELOPE_PATH.with_suffix(".json").read_text())
    assert card["sha256"] == sha256_file(REACH_ENVELOPE_PATH)
    env = envelope_of(bundle)
    assert len(env) == card["records"] and envelope_of(bundle) is env
    assert env.height.min() > 0.0 and env.height.max() < 1.3


def test_the_whole_body_pipeline_draws_from_the_standing_places_of_its_body(bundle):
    from service.core.wholebody.pipeline import WholeBodyRun

    cup, board, wall = high_shelf_parts()
    run = WholeBodyRun(bundle, cup, "right")
    dirs, _, tall = run.reaching_field(board, [wall], 8, 0, betas=betas(2.0))
    assert tall["body"]["height_m"] == pytest.approx(1.89, abs=0.02) and not tall["body_reach_fallback"]
    assert tall["counts"]["body_reach"] == tall["directions"] and len(dirs) == 8
    _, _, short = run.reaching_field(board, [wall], 8, 0, betas=betas(-2.0))
    assert short["body_reach_fallback"] and short["dropped"]["too_high_for_body"] == short["counts"]["wiggle_room"]
    _, _, paper = run.reaching_field(board, [wall], 8, 0, body_reach=False)
    assert "dropped" not in paper and paper["directions"] == paper["counts"]["wiggle_room"]
