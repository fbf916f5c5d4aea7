"""``grasp-service eval creach`` pieces on the committed sample set: k-means requests, the supported subset, the
table, the model-card update and the preview grid."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.core.render import decode_png
from service.training.eval.creach import eval_requests, evaluate, format_table, render_preview, update_card
from service.training.synth.reaches import load_split
from tests.helpers.paths import DATA

SAMPLE = DATA / "reaches_sample"


def test_requests_cross_height_and_direction_centres():
    rec = load_split(SAMPLE, "train")
    req = eval_requests(rec, "left", k=4, seed=0)
    assert req.targets.shape == (16, 3) and req.approach.shape == (16, 3)
    np.testing.assert_allclose(np.linalg.norm(req.approach, axis=1), 1.0)
    assert len(np.unique(req.height)) == 4 and len(np.unique(np.round(req.elevation_deg, 6))) == 4
    np.testing.assert_allclose(req.targets[:, 2], req.height)
    np.testing.assert_allclose(np.degrees(np.arcsin(req.approach[:, 2])), req.elevation_deg, atol=1e-9)
    # supported = the split holds a reach of that side within 0.1 m of height and 10 deg of elevation
    sel = rec["grasp_type"] == 1
    elev = np.degrees(np.arcsin(rec["direction"][sel, 1]))
    for h, e, s in zip(req.height, req.elevation_deg, req.supported, strict=True):
        near = (np.abs(rec["height"][sel] - h) < 0.1) & (np.abs(elev - e) < 10.0)
        assert s == bool(near.any())


@pytest.mark.slow
def test_evaluate_table_card_and_preview(bundle, tmp_path):
    results = evaluate(bundle, SAMPLE, k=3, seed=1, split="train", diversity_pairs=3)
    for side in ("right", "left"):
        arm = results["arms"][side]
        fixed, raw = arm["corrected"]["supported"], arm["network_only"]["supported"]
        assert fixed["pairs"] == arm["supported_pairs"] >= 1
        assert fixed["wrist_cm"] < raw["wrist_cm"] and fixed["direction_deg"] < raw["direction_deg"]
        assert arm["corrected"]["all"]["lowest_z_cm"] < 1e-3 < arm["network_only"]["all"]["lowest_z_cm"]
        assert arm["corrected"]["diversity_cm"] > 0 and arm["corrected"]["ms_per_body"] > 0
        every = arm["corrected"]["all"]
        assert 0.0 <= every["balanced_share"] <= 1.0 and np.isfinite(every["balance_margin_cm"])
        assert every["both_legs_share"] <= 1.0 and 0.0 <= every["trunk_lean_deg"] < 180.0
        bands = arm["corrected"]["supported_by_band"]
        assert sum(b["pairs"] for b in bands.values()) == fixed["pairs"]
    table = format_table(results)
    main, by_band = table.split("\n\n", 1)
    assert len(main.splitlines()) == 2 + 8 and "network only" in main
    band_rows = [ln for ln in by_band.splitlines() if ln.startswith("| right |") or ln.startswith("| left |")]
    assert len(band_rows) == sum(len(results["arms"][s]["corrected"]["supported_by_band"]) for s in ("right", "left"))
    card = tmp_path / "creach.json"
    card.write_text(json.dumps({"sha256": "abc", "figures": {"validation": {"x": 1}}}))
    assert not update_card(card, results, "cmd", "other")
    assert update_card(card, results, "cmd", "abc")
    figures = json.loads(card.read_text())["figures"]
    assert figures["validation"] == {"x": 1}
    assert figures["eval"]["right_corrected_supported"]["wrist_cm"] == pytest.approx(
        results["arms"]["right"]["corrected"]["supported"]["wrist_cm"], abs=1e-3)
    png = render_preview(bundle, tmp_path / "p.png", heights=(0.3, 1.5), per_row=2, size=64)
    img = decode_png(png.read_bytes())
    assert img.shape[1] == 2 * 2 * 64 and img.shape[0] == 2 * 64 + 3
    assert (img < 250).any()  # something was drawn
