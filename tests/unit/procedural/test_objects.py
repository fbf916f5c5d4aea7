"""Procedural objects: every family valid (watertight where solid) and 3–30 cm, shapes that are what they are named,
stable splits."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from service.procedural import objects as O

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def built() -> dict[tuple[str, int], O.ProceduralObject]:
    return {(fam, s): O.make_object(fam, s) for fam in O.FAMILIES for s in SEEDS}


def test_at_least_twelve_families_including_the_named_ones():
    assert len(O.FAMILIES) >= 12
    for fam in ("box", "cylinder", "sphere", "capsule", "cone", "torus", "mug", "bottle", "wine_glass", "bowl",
                "plate", "hammer", "pan", "convex_hull", "superquadric", "toy"):
        assert fam in O.FAMILIES


@pytest.mark.parametrize("family", list(O.FAMILIES))
def test_every_family_is_watertight_sized_and_centred(built, family):
    solid = family not in O.SURFACE_FAMILIES
    for s in SEEDS:
        obj = built[(family, s)]
        m = obj.mesh
        assert obj.spec.solid is solid
        if solid:
            assert m.is_watertight and m.is_winding_consistent and m.volume > 0, (family, s)
        else:  # a single-sided open surface: consistently wound, with a boundary, flagged as not a solid
            assert not m.is_watertight and m.is_winding_consistent and m.area > 0, (family, s)
        assert O.MIN_EXTENT_M <= m.extents.max() <= O.MAX_EXTENT_M, (family, s, m.extents)
        lo, hi = m.bounds
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
        assert len(m.vertices) >= O.MIN_VERTICES
        assert O.check_object(m, solid) == []


def test_instances_of_a_family_differ(built):
    for fam in O.FAMILIES:
        hashes = {built[(fam, s)].content_hash() for s in SEEDS}
        assert len(hashes) == len(SEEDS), fam


def test_generation_is_deterministic(built):
    again = O.make_object("mug", 1)
    assert again.content_hash() == built[("mug", 1)].content_hash()
    assert again.params == built[("mug", 1)].params


def test_shapes_are_what_they_are_named(built):
    for s in SEEDS:
        # one through-hole: handle of the mug, hole of the torus → genus 1 (Euler number 0)
        assert built[("mug", s)].mesh.euler_number == 0
        assert built[("torus", s)].mesh.euler_number == 0
        for fam in ("box", "sphere", "cylinder", "bottle", "wine_glass", "bowl", "plate", "hammer", "pan"):
            assert built[(fam, s)].mesh.euler_number == 2, (fam, s)
        # hollow and open vessels hold far less material than their convex hulls
        for fam in ("mug", "wine_glass", "bowl", "pan"):
            m = built[(fam, s)].mesh
            assert m.volume < 0.5 * m.convex_hull.volume, (fam, s)
        # convex families are convex
        for fam in ("box", "sphere", "cylinder", "cone", "capsule", "convex_hull"):
            m = built[(fam, s)].mesh
            assert m.volume == pytest.approx(m.convex_hull.volume, rel=0.01), (fam, s)
        # a plate is flat; a sphere is round; a hammer is long
        assert built[("plate", s)].mesh.extents.min() < 0.3 * built[("plate", s)].mesh.extents.max()
        ext = built[("sphere", s)].mesh.extents
        assert ext.max() - ext.min() < 0.02 * ext.max()
        h = built[("hammer", s)].mesh.extents
        assert h[2] > 2.0 * h[1]


def test_listing_is_deterministic_and_stable_under_growth():
    a = O.list_objects(20, seed=3)
    b = O.list_objects(20, seed=3)
    assert a == b
    bigger = O.list_objects(40, seed=3)
    assert [s for s in bigger if s.index < 20] == a  # listing more never reshuffles earlier instances
    other = O.list_objects(20, seed=4)
    assert [s.seed for s in other] != [s.seed for s in a]
    ids = [s.object_id for s in bigger]
    assert len(ids) == len(set(ids))
    assert len({s.seed for s in bigger}) == len(bigger)


def test_splits_hold_out_whole_families():
    specs = O.list_objects(200, catalogue="v2")
    parts = O.split_objects(specs)
    assert set(parts) == {"train", "val", "test"}
    train_fams = {s.family for s in parts["train"]} | {s.family for s in parts["val"]}
    for fam in O.DEFAULT_TEST_FAMILIES:
        assert fam not in train_fams
        assert all(s.split == "test" and s.held_out_family for s in specs if s.family == fam)
    # the other families split ~80/10/10 by instance
    seen = [s for s in specs if not s.held_out_family]
    frac = {k: np.mean([s.split == k for s in seen]) for k in ("train", "val", "test")}
    assert 0.76 < frac["train"] < 0.84 and 0.07 < frac["val"] < 0.13 and 0.07 < frac["test"] < 0.13
    for fam in O.FAMILIES:
        if fam not in O.DEFAULT_TEST_FAMILIES:
            assert {s.split for s in specs if s.family == fam} == {"train", "val", "test"}


def test_custom_families_and_errors():
    specs = O.list_objects(5, families=["box", "torus"], test_families=["torus"])
    assert {s.family for s in specs} == {"box", "torus"}
    assert all(s.split == "test" for s in specs if s.family == "torus")
    with pytest.raises(KeyError):
        O.list_objects(5, families=["teapot"])
    with pytest.raises(KeyError):
        O.make_object("teapot", 0)
    with pytest.raises(ValueError):
        O.list_objects(5, fractions=(0.5, 0.1, 0.1))


def test_generate_split_builds_only_that_split():
    objs = O.generate_split("val", n_per_family=10, families=["box", "sphere"])
    assert objs and all(o.spec.split == "val" for o in objs)
    assert all(o.spec.object_id.startswith(("box-", "sphere-")) for o in objs)
    with pytest.raises(ValueError):
        O.generate_split("holdout")


def test_write_objects_round_trips(tmp_path):
    objs = [O.generate(s) for s in O.list_objects(2, families=["mug", "toy"])]
    manifest = json.loads(O.write_objects(objs, tmp_path).read_text())["objects"]
    assert [e["object_id"] for e in manifest] == [o.spec.object_id for o in objs]
    for e, o in zip(manifest, objs, strict=True):
        mesh = trimesh.load(tmp_path / e["path"], process=False)
        assert mesh.is_watertight and len(mesh.faces) == e["n_faces"]
        np.testing.assert_allclose(mesh.vertices, o.mesh.vertices, atol=1e-6)
        assert e["split"] in O.SPLITS and (e["family"] != "mug" or e["split"] == "test")
