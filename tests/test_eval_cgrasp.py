"""``grasp-service eval cgrasp`` machinery: direction centres, a tiny end-to-end run, the tables and the pictures."""

from __future__ import annotations

import numpy as np
import pytest

from service.core import render
from service.core.bundle import ModelBundle
from service.training import eval_cgrasp as ev
from tests.test_grasping import random_checkpoints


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


@pytest.mark.slow
def test_tiny_eval_reports_every_config_and_writes_pictures(tmp_path):
    bundle = ModelBundle.load(torch_threads=1)
    bundle.checkpoint_dir = random_checkpoints(tmp_path)
    rep = ev.run_eval(bundle, per_family=1, centres=2, samples=2, batch=2, volume_per_object=1,
                      heatmap=tmp_path / "heat.png", preview=tmp_path / "preview.png", progress=False)
    assert set(rep["configs"]) == {"CGrasp", "CGrasp + polish", "baseline", "baseline + polish"}
    for c in rep["configs"].values():
        assert c["grasps"] == 3 * 2 * 2
        assert c["direction_error_deg"]["n"] == 12
        assert 0.0 <= c["contact_ratio"] <= 1.0 and c["volume_grasps"] == 3
        assert set(c["per_family"]) == {"mug", "wine_glass", "pan"}
        assert c["diversity_cm"] > 0 and c["diversity_palm_direction_cm"] > 0
    table = ev.format_tables(rep)
    assert "mean / median / p90" in table and "diversity cm (DESIGN)" in table
    for name in ("heat.png", "preview.png"):
        img = render.decode_png((tmp_path / name).read_bytes())
        assert img.shape[0] > 100 and img.std() > 1
