"""``grasp-service eval cgrasp`` machinery: direction centres, a tiny end-to-end run, the tables and the pictures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.core import render
from service.training.eval import cgrasp as ev


def test_spherical_kmeans_finds_separated_clusters():
    rng = np.random.default_rng(0)
    axes = np.eye(3)
    x = np.concatenate([a + 0.05 * rng.standard_normal((50, 3)) for a in axes])
    c = ev.spherical_kmeans(x, 3, seed=1)
    np.testing.assert_allclose(np.linalg.norm(c, axis=1), 1.0)
    assert sorted(np.argmax(np.abs(c), axis=1).tolist()) == [0, 1, 2]
    assert np.min(np.max(c @ axes.T, axis=0)) > 0.98


def test_palm_direction_centres_are_unit_vectors_in_the_object_frame():
    c = ev.palm_direction_centres(k=20)
    assert c.shape == (20, 3)
    np.testing.assert_allclose(np.linalg.norm(c, axis=1), 1.0)


def test_articulation_ceiling_bounds_finger_only_diversity(bundle):
    """Flat against fist with the root rotation undone is the fingers' widest spread: a few cm on a ~20 cm hand,
    more than any random curls reach, and below the paper's 6.7 cm (the reason the headline leaves the roll free)."""
    from service.core import metrics
    from service.core.bodies.hand_poses import FINGER_JOINTS, curl_pose
    from service.core.grasp.hand import hand_spec

    spec = hand_spec(bundle)
    ceiling = ev.articulation_ceiling_cm(spec)
    assert 3.0 < ceiling < 6.7
    rest_joints = spec.right(betas=torch.zeros(1, 10)).joints[0, :16].detach().double().numpy()
    rng = np.random.default_rng(0)
    poses = [curl_pose(rest_joints, {f: tuple(rng.uniform(0.0, 1.5, 3)) for f in FINGER_JOINTS}) for _ in range(12)]
    with torch.no_grad():
        out = spec.right(betas=torch.zeros(12, 10), hand_pose=torch.tensor(np.stack(poses), dtype=torch.float32))
    curls = metrics.pose_diversity_cm(out.vertices.numpy(), out.joints[:, 0].numpy(), np.stack([np.eye(3)] * 12))
    assert 0.5 < curls < ceiling


@pytest.mark.slow
def test_tiny_eval_reports_every_config_and_writes_pictures(tmp_path, random_bundle):
    rep = ev.run_eval(random_bundle, per_family=1, centres=2, samples=2, batch=2, volume_per_object=1,
                      heatmap=tmp_path / "heat.png", preview=tmp_path / "preview.png", progress=False)
    assert set(rep["configs"]) == {"CGrasp", "CGrasp + polish", "baseline", "baseline + polish"}
    for c in rep["configs"].values():
        assert c["grasps"] == 3 * 2 * 2
        assert c["direction_error_deg"]["n"] == 12
        assert 0.0 <= c["contact_ratio"] <= 1.0 and c["volume_grasps"] == 3
        assert set(c["per_family"]) == {"mug", "wine_glass", "pan"}
        assert c["diversity_cm"] > 0 and c["diversity_articulation_cm"] > 0
        assert c["diversity_articulation_cm"] < rep["articulation_ceiling_cm"]
    table = ev.format_tables(rep)
    assert "mean / median / p90" in table and "diversity cm (wrist + palm direction aligned)" in table
    for name in ("heat.png", "preview.png"):
        img = render.decode_png((tmp_path / name).read_bytes())
        assert img.shape[0] > 100 and img.std() > 1
