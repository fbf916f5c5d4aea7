"""``grasp-service eval wholebody`` and ``eval contact-ceiling`` pieces: the profiles the eval runs, its table, the
run that also measures the stage-2 bodies, and a body for every candidate."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.errors import ModelUnavailable
from service.core.wholebody.pipeline import synthesize_wholebody
from service.core.wholebody.profiles import PROFILES, get_profile
from service.procedural import scenes
from service.training.eval.contact_ceiling import every_candidate_wholebody
from service.training.eval.wholebody import _run_profile, plausibility_by_band, staged_run, summarise


def test_eval_runs_paper_with_the_contact_stage_after_it():
    run = _run_profile("paper")
    paper = PROFILES["paper"]
    assert (run.name, run.lr, run.stage1_iterations, run.stage2_iterations, run.subset, run.floored) == \
        (paper.name, paper.lr, paper.stage1_iterations, paper.stage2_iterations, paper.subset, paper.floored)
    assert run.contact_iterations == PROFILES["fast"].contact_iterations > 0 == paper.contact_iterations
    assert _run_profile("flex") is PROFILES["fast"]

    def record(profile: str, time_s: float, contact: float, height: float = 0.9, margin: float | None = 4.0,
               lean: float = 20.0, head: float = 0.0) -> dict:
        return {"profile": profile, "time_s": time_s, "cpu_s": time_s, "body_receptacle_penetration_pct": 0.1,
                "hand_object_penetration_pct": 0.5, "hand_object_contact_ratio": contact,
                "hand_match_error_mm": 1.0, "lowest_vertex_z_m": 0.0, "touching": True, "object_height_m": height,
                "balance_margin_cm": margin, "balanced": margin is not None and margin >= 0,
                "left_leg_supported": True, "right_leg_supported": margin is not None, "trunk_lean_deg": lean,
                "head_in_receptacle_share": head, "centre_of_pressure_distance_cm": 3.0}

    records = [record("fast", 2.0, 0.1), record("fast", 2.0, 0.1, height=0.2, margin=-2.0, lean=60.0, head=0.2),
               record("fast", 2.0, 0.1, height=1.8, margin=None), record("fast_stages_1_2", 2.0, 0.15),
               record("paper", 20.0, 0.15), record("paper_contact", 20.5, 0.1)]
    per_spot = [{"spot": "a", "profile": p, "diversity_cm": d}
                for p, d in (("fast", 50.0), ("paper", 40.0), ("paper_contact", 41.0))]
    rows = {r["profile"]: r for r in summarise(records, per_spot, ["fast", "paper", "paper_contact"])}
    assert (rows["paper"]["body_diversity_cm"], rows["paper_contact"]["body_diversity_cm"]) == (40.0, 41.0)
    assert rows["paper"]["time_ratio_vs_fast"] == 10.0 and rows["paper_contact"]["time_ratio_vs_fast"] == 10.25
    assert rows["paper_contact"]["hand_object_contact_ratio"] == 0.1
    fast = rows["fast"]
    assert fast["balanced_pct"] == pytest.approx(100 / 3) and fast["balance_margin_cm"] == pytest.approx(1.0)
    assert fast["both_legs_supported_pct"] == pytest.approx(200 / 3)
    assert fast["head_inside_pct"] == pytest.approx(100 / 3)
    assert fast["trunk_lean_deg"] == pytest.approx(100 / 3) and fast["trunk_lean_deg_0.6_1.2"] == 20.0
    bands = {(b["profile"], tuple(b["band_m"])): b for b in plausibility_by_band(records, ["fast"])}
    assert set(bands) == {("fast", (0.0, 0.4)), ("fast", (0.6, 1.2)), ("fast", (1.6, None))}
    assert bands[("fast", (0.0, 0.4))]["balanced_pct"] == 0.0 and bands[("fast", (0.6, 1.2))]["balanced_pct"] == 100.0
    assert np.isnan(bands[("fast", (1.6, None))]["balance_margin_cm"])


@pytest.mark.slow
def test_every_candidate_returns_a_body_per_candidate_and_marks_the_chosen_one(bundle):
    scene = scenes.sample_scene()
    kw = dict(num_samples=1, seed=0, candidates=3, max_iterations=2)
    try:
        ranked = synthesize_wholebody(bundle, scene.object, scene.receptacle, "right", **kw)
    except ModelUnavailable:
        pytest.skip("no cgrasp/refinenet/creach checkpoints in this checkout")
    every = every_candidate_wholebody(bundle, scene.object, scene.receptacle, "right", **kw)
    assert [s.guide["candidate"] for s in every.samples] == [0, 1, 2]
    chosen = [s for s in every.samples if s.guide["chosen"]]
    assert len(chosen) == 1 and chosen[0].guide["candidate"] == ranked.samples[0].guide["candidate"]
    assert np.allclose(chosen[0].hand_vertices, ranked.samples[0].hand_vertices)
    assert all(np.allclose(s.approach_direction, ranked.samples[0].approach_direction) for s in every.samples)
    assert len({s.mano["hand_pose"][0] for s in every.samples}) == 3  # three different guiding hands


@pytest.mark.slow
def test_staged_run_is_the_service_run_plus_its_stage2_bodies(bundle):
    """The eval's fast rows: the final bodies are the service's, and the stage-2 bodies (its "stages 1–2" row) are
    measured with the same figures and differ only where the contact stage works (the grasping arm and hand)."""
    scene = scenes.sample_scene()
    prof = get_profile("fast").capped(20)
    try:
        ref = synthesize_wholebody(bundle, scene.object, scene.receptacle, "right", num_samples=2, seed=0,
                                   profile=prof)
    except ModelUnavailable:
        pytest.skip("no cgrasp/refinenet/creach checkpoints in this checkout")
    res, stage2 = staged_run(bundle, scene.object, scene.receptacle, "right", num_samples=2, seed=0, profile=prof)
    assert len(stage2) == len(res.samples) == 2
    for s, r, (metrics, smplx) in zip(res.samples, ref.samples, stage2, strict=True):
        com = s.metrics.pop("centre_of_mass_m")
        np.testing.assert_allclose(com, r.metrics.pop("centre_of_mass_m"), atol=1e-9)
        assert s.metrics == pytest.approx(r.metrics, abs=1e-9)
        s.metrics["centre_of_mass_m"] = com
        np.testing.assert_allclose(s.smplx["body_pose"], r.smplx["body_pose"], atol=1e-9)
        assert metrics.keys() == s.metrics.keys()
        moved = {k for k, v in smplx.items() if k not in ("gender", "body_model") and not np.allclose(v, s.smplx[k])}
        assert moved <= {"body_pose", "right_hand_pose"} and "right_hand_pose" in moved
