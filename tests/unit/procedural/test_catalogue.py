"""Weighted draws across the families, ids resolved without listing, the shipped grasp set's objects still found
(same ids, seeds, splits and meshes), and the survey / preview command."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from service.core.paths import REPO_ROOT
from service.procedural import catalogue as C
from service.procedural import objects as O
from service.procedural.survey import render_preview, survey_families

GRASPS = REPO_ROOT / "datasets" / "grasps"


def test_a_draw_follows_the_weights_and_keeps_held_out_families_out_of_training():
    draw = C.draw_objects(2000, "train", seed=0)
    assert len({s.object_id for s in draw}) == 2000 and all(s.split == "train" for s in draw)
    fams = C.draw_families("train")
    assert not set(fams) & set(O.DEFAULT_TEST_FAMILIES)
    counts = collections.Counter(s.family for s in draw)
    total = sum(fams.values())
    for fam, w in fams.items():  # a smooth weighted round robin: within one of the exact share
        assert abs(counts[fam] - 2000 * w / total) <= 1.0, fam
    assert set(counts) == set(fams) and len(counts) == len(O.FAMILIES) - len(O.DEFAULT_TEST_FAMILIES)
    # each family's instances in index order: the same specs any listing holds
    for fam in ("turned", "box"):
        listed = [s for s in O.list_objects(max(s.index for s in draw if s.family == fam) + 1, families=[fam])
                  if s.split == "train"]
        assert [s for s in draw if s.family == fam] == listed


def test_a_longer_draw_begins_with_a_shorter_one_and_splits_are_disjoint():
    long = C.draw_objects(600, "train", seed=3)
    assert C.draw_objects(250, "train", seed=3) == long[:250]
    val, test = C.draw_objects(200, "val", seed=3), C.draw_objects(300, "test", seed=3)
    ids = [{s.object_id for s in d} for d in (long, val, test)]
    assert not (ids[0] & ids[1]) and not (ids[0] & ids[2]) and not (ids[1] & ids[2])
    assert {"mug", "wine_glass", "pan"} <= {s.family for s in test}  # held-out families: test draws only
    assert all(s.split == "test" for s in test) and all(s.split == "val" for s in val)
    assert C.draw_objects(50, "train", seed=4) != long[:50]


def test_draw_options_and_errors():
    solid = C.draw_objects(300, solid_only=True)
    assert all(s.solid for s in solid) and "open_shell" not in {s.family for s in solid}
    assert any(not s.solid for s in C.draw_objects(300))
    two = C.draw_objects(30, weights={"slab": 2.0, "tool": 1.0})
    assert collections.Counter(s.family for s in two) == {"slab": 20, "tool": 10}
    old = C.draw_objects(100, catalogue="v1")
    assert {s.family for s in old} <= set(O.CATALOGUES["v1"])
    with pytest.raises(KeyError):
        C.draw_objects(5, weights={"teapot": 1.0})
    with pytest.raises(KeyError):
        C.draw_objects(5, weights={"slab": 1.0}, catalogue="v1")
    with pytest.raises(ValueError):
        C.draw_objects(5, "holdout")
    with pytest.raises(ValueError):
        C.draw_objects(5, "train", weights={"mug": 1.0})  # a held-out family has no training instances


def test_resolve_spec_is_what_the_listing_holds():
    for seed in (0, 7):
        for spec in O.list_objects(3, seed=seed, catalogue="v2"):
            assert C.resolve_spec(spec.object_id, seed) == spec
    for bad in ("teapot-0001", "box", "box-x1"):
        with pytest.raises(KeyError):
            C.resolve_spec(bad)


MANIFESTS = sorted((REPO_ROOT / "datasets").glob("grasps*/manifest_*.json"))


@pytest.mark.skipif(not (GRASPS / "manifest_train.json").is_file(), reason="datasets/grasps not present")
@pytest.mark.parametrize("path", MANIFESTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_the_shipped_grasp_sets_objects_resolve_unchanged(path: Path):
    """The committed grasp sets' objects are found by :func:`resolve_spec` and in the v2 listing; those of catalogue
    v1's families also the way the first trainers found them (``list_objects(index + 1, seed=object_seed)``, by
    id); all with the same seed and split, and their rebuilt meshes have the manifest's content hashes (one object
    per family). ``datasets/grasps`` was made from catalogue v1 alone."""
    manifest = json.loads(path.read_text())
    entries = manifest["objects"]
    top = max(e["index"] for e in entries) + 1
    listed = {s.object_id: s for s in O.list_objects(top, seed=manifest["object_seed"])}
    listed_v2 = {s.object_id: s for s in O.list_objects(top, seed=manifest["object_seed"], catalogue="v2")}
    seen = set()
    for e in entries:
        spec = listed_v2[e["object_id"]]
        assert spec == C.resolve_spec(e["object_id"], manifest["object_seed"])
        if spec.family in O.CATALOGUES["v1"]:
            assert listed[e["object_id"]] == spec
        else:
            assert path.parent.name != "grasps", "datasets/grasps was made from catalogue v1"
        assert (spec.family, spec.index, spec.seed, spec.split) == (e["family"], e["index"], e["seed"], e["split"])
        if spec.family not in seen:
            seen.add(spec.family)
            assert O.generate(spec).content_hash() == e["content_sha256"], e["object_id"]


def test_survey_and_preview(tmp_path: Path):
    report = survey_families(3, families=["slab", "open_shell"])
    for fam in ("slab", "open_shell"):
        r = report["families"][fam]
        assert r["valid"] == 3 and r["valid_first_draw"] <= 3 and r["ms"]["p50"] > 0
        assert 3.0 <= r["extent_cm"]["min"] <= r["extent_cm"]["max"] <= 30.0
    assert report["families"]["open_shell"]["solid"] is False
    png = render_preview(tmp_path / "p.png", per_family=2, families=["slab", "turned", "tool"], size=48)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(KeyError):
        render_preview(tmp_path / "q.png", families=["teapot"])


def test_cli_synth_objects(tmp_path: Path):
    from service.cli import main

    out = tmp_path / "survey.json"
    res = CliRunner().invoke(main, ["synth", "objects", "--catalogue", "v1", "--survey", "1", "--survey-out",
                                    str(out), "--preview", str(tmp_path / "grid.png"), "--per-family", "1"])
    assert res.exit_code == 0, res.output
    report = json.loads(out.read_text())
    assert set(report["families"]) == set(O.CATALOGUES["v1"]) and (tmp_path / "grid.png").is_file()
    assert CliRunner().invoke(main, ["synth", "objects", "--catalogue", "v9"]).exit_code != 0
