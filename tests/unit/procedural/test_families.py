"""The catalogue-v2 families: valid over many seeds (watertight where they claim to be), deterministic, and shaped
like the things they are named after; the v1 families untouched by their arrival."""

from __future__ import annotations

import numpy as np
import pytest

from service.procedural import objects as O
from service.procedural.families import NEW_FAMILIES

N_SEEDS = 24


@pytest.fixture(scope="module")
def many() -> dict[str, list[O.ProceduralObject]]:
    return {fam: [O.generate(s) for s in O.list_objects(N_SEEDS, families=[fam])] for fam in NEW_FAMILIES}


def test_the_new_families_are_there_and_appended_to_v1():
    for fam in ("superellipsoid", "turned", "swept", "handle", "slab", "handled_box", "tool", "figurine",
                "convex_union", "open_shell"):
        assert fam in O.FAMILIES and fam not in O.CATALOGUES["v1"]
    assert O.CATALOGUES["v2"][:len(O.CATALOGUES["v1"])] == O.CATALOGUES["v1"]
    assert len(O.CATALOGUES["v1"]) == 16 and set(O.CATALOGUES["v2"]) == set(O.FAMILIES)
    assert set(O.SURFACE_FAMILIES) == {"open_shell"}


@pytest.mark.parametrize("family", list(NEW_FAMILIES))
def test_every_instance_is_valid_over_many_seeds(many, family):
    solid = family not in O.SURFACE_FAMILIES
    first_draws = 0
    for obj in many[family]:
        m, where = obj.mesh, (family, obj.spec.object_id)
        assert obj.spec.solid is solid and O.check_object(m, solid, strict=True) == [], where
        if solid:
            assert m.is_watertight and m.volume > 0, where
        else:
            assert not m.is_watertight and obj.params["solid"] is False, where
        assert m.is_winding_consistent, where
        assert O.MIN_EXTENT_M <= m.extents.max() <= O.MAX_EXTENT_M, where
        assert O.MIN_VERTICES <= len(m.vertices) <= O.MAX_VERTICES, where
        np.testing.assert_allclose(m.bounds.sum(0) / 2, 0.0, atol=1e-9)
        first_draws += obj.params["attempt"] == 0
    assert first_draws >= 0.9 * N_SEEDS, (family, first_draws)


@pytest.mark.parametrize("family", list(NEW_FAMILIES))
def test_generation_is_deterministic_and_instances_differ(many, family):
    spec = O.list_objects(2, families=[family])[1]
    again = O.generate(spec)
    assert again.content_hash() == many[family][1].content_hash()
    assert again.params == many[family][1].params
    assert len({o.content_hash() for o in many[family]}) == N_SEEDS


def _kind(objs: list[O.ProceduralObject], *kinds: str) -> list[O.ProceduralObject]:
    return [o for o in objs if o.params.get("kind") in kinds]


def test_shapes_are_what_they_are_named(many):
    for o in many["superellipsoid"]:  # exponents up to 2 keep a superellipsoid convex
        assert o.mesh.volume == pytest.approx(o.mesh.convex_hull.volume, rel=0.02)
    for o in _kind(many["turned"], "bottle", "can", "cup", "vase", "bowl", "jar"):  # turned: round about z
        ext = o.mesh.extents
        assert abs(ext[0] - ext[1]) < 0.02 * ext[0], o.spec.object_id
    for o in _kind(many["turned"], "cup", "vase", "bowl"):  # vessels are hollow and open
        assert o.mesh.volume < 0.6 * o.mesh.convex_hull.volume and o.mesh.euler_number == 2
    for o in many["handled_box"]:  # a handle (or a crate's slots) makes a hole through the solid
        assert o.mesh.euler_number <= 0, o.spec.object_id
    for o in _kind(many["swept"], "rod") + many["tool"]:  # long things
        ext = np.sort(o.mesh.extents)
        assert ext[2] > 2.0 * ext[0], o.spec.object_id
    for o in [o for o in many["swept"] if o.params["kind"] != "rod"] + _kind(many["handle"], "loop"):
        assert o.mesh.volume < 0.75 * o.mesh.convex_hull.volume, o.spec.object_id  # bent tubes
    slabs = many["slab"]
    assert min(o.mesh.extents.min() for o in slabs) < 0.01  # thin and flat things under a centimetre
    for o in _kind(slabs, "phone"):
        assert 0.0075 <= o.mesh.extents.min() <= 0.0101
    for o in many["open_shell"]:
        _, counts = np.unique(o.mesh.edges_sorted, axis=0, return_counts=True)
        assert counts.max() == 2 and np.any(counts == 1)  # an edge-manifold surface with a boundary
    kinds = {fam: {o.params.get("kind") for o in objs} for fam, objs in many.items()}
    assert len(kinds["turned"]) >= 5 and len(kinds["tool"]) >= 4 and len(kinds["slab"]) >= 5


def test_adding_families_changes_no_v1_instance():
    v1 = O.list_objects(6, seed=5, catalogue="v1")
    v2 = O.list_objects(6, seed=5, catalogue="v2")
    assert O.list_objects(6, seed=5) == v1  # listing lists v1 unless asked, as the shipped sets' commands expect
    assert v2[:len(v1)] == v1  # the v2 listing begins with the v1 listing, instance for instance
    assert {s.family for s in v1} == set(O.CATALOGUES["v1"])
    old = O.list_objects(6, seed=5, families=list(O.CATALOGUES["v1"]))
    assert old == v1
    with pytest.raises(KeyError):
        O.list_objects(2, catalogue="v9")


def test_v1_families_get_one_draw_and_no_attempt_param():
    obj = O.make_object("toy", 4)
    assert "attempt" not in obj.params and obj.spec.solid
