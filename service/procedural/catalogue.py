"""Weighted draws across the object families, and instance specs resolved from their ids.

:func:`draw_objects` lists ``n`` instances of one split mixed across the families in proportion to weights (by
default :data:`DEFAULT_WEIGHTS`, which leans towards the everyday kinds a real set holds: turned bottles, cans and
fruit; handles; slabs; tools; toy figures). The order is a smooth weighted round robin that does not depend on
``n``, so a longer draw begins with every shorter one (a synthesiser can grow its set in resumable shards), and each
family's instances are taken in index order, so a draw is made of the same instances any listing holds. Held-out
families have no train or val instances and appear only in test draws.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence

from service.procedural.objects import (
    CATALOGUES,
    DEFAULT_FRACTIONS,
    DEFAULT_TEST_FAMILIES,
    FAMILIES,
    LATEST_CATALOGUE,
    SPLITS,
    SURFACE_FAMILIES,
    ObjectSpec,
    check_families,
    instance_spec,
)

# Relative weights of the families in a draw (catalogue v2); see docs/decisions/object-families.md for the mix.
DEFAULT_WEIGHTS: dict[str, float] = {
    "box": 3.0, "cylinder": 3.0, "sphere": 2.0, "capsule": 2.0, "cone": 2.0, "torus": 2.0,
    "mug": 3.0, "bottle": 3.0, "wine_glass": 3.0, "bowl": 2.0, "plate": 2.0, "hammer": 3.0, "pan": 3.0,
    "convex_hull": 3.0, "superquadric": 3.0, "toy": 4.0,
    "superellipsoid": 8.0, "turned": 12.0, "swept": 5.0, "handle": 8.0, "slab": 8.0, "handled_box": 4.0,
    "tool": 8.0, "figurine": 6.0, "convex_union": 5.0, "open_shell": 2.0,
}


def _instances(family: str, split: str, seed: int, test_families: Sequence[str],
               fractions: tuple[float, float, float]) -> Iterator[ObjectSpec]:
    index = 0
    while True:
        spec = instance_spec(family, index, seed, test_families, fractions)
        if spec.split == split:
            yield spec
        index += 1


def draw_families(split: str = "train", *, weights: Mapping[str, float] | None = None,
                  catalogue: str = LATEST_CATALOGUE, solid_only: bool = False,
                  test_families: Sequence[str] = DEFAULT_TEST_FAMILIES) -> dict[str, float]:
    """The families a draw of ``split`` takes from, with their weights: the catalogue's families with a positive
    weight, less held-out families outside ``test`` and, with ``solid_only``, the open surfaces."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}")
    if catalogue not in CATALOGUES:
        raise KeyError(f"unknown catalogue {catalogue!r}; known: {sorted(CATALOGUES)}")
    w = dict(DEFAULT_WEIGHTS if weights is None else weights)
    check_families(list(w), test_families)
    outside = sorted(set(w) - set(CATALOGUES[catalogue]))
    if weights is not None and outside:
        raise KeyError(f"families not in catalogue {catalogue!r}: {outside}")
    out = {f: float(w[f]) for f in CATALOGUES[catalogue]
           if w.get(f, 0.0) > 0.0 and (split == "test" or f not in test_families)
           and not (solid_only and f in SURFACE_FAMILIES)}
    if not out:
        raise ValueError("no family to draw from")
    return out


def draw_objects(n: int, split: str = "train", *, seed: int = 0, weights: Mapping[str, float] | None = None,
                 catalogue: str = LATEST_CATALOGUE, solid_only: bool = False,
                 test_families: Sequence[str] = DEFAULT_TEST_FAMILIES,
                 fractions: tuple[float, float, float] = DEFAULT_FRACTIONS) -> list[ObjectSpec]:
    """``n`` instances of ``split`` mixed across the families in proportion to ``weights`` (deterministic; a longer
    draw begins with every shorter one; no instance twice)."""
    fams = draw_families(split, weights=weights, catalogue=catalogue, solid_only=solid_only,
                         test_families=test_families)
    check_families(list(fams), test_families, fractions)
    total = sum(fams.values())
    current = dict.fromkeys(fams, 0.0)
    sources = {f: _instances(f, split, seed, test_families, fractions) for f in fams}
    out = []
    for _ in range(n):
        for f, w in fams.items():
            current[f] += w
        pick = max(fams, key=lambda f: current[f])  # the first family wins ties: catalogue order
        current[pick] -= total
        out.append(next(sources[pick]))
    return out


def resolve_spec(object_id: str, seed: int = 0, test_families: Sequence[str] = DEFAULT_TEST_FAMILIES,
                 fractions: tuple[float, float, float] = DEFAULT_FRACTIONS) -> ObjectSpec:
    """The spec of ``<family>-<index>`` under base seed ``seed``, without listing: what :func:`list_objects` and
    :func:`draw_objects` hold for that id (a manifest's ``object_id`` and ``object_seed`` find their object)."""
    family, _, index = object_id.rpartition("-")
    if family not in FAMILIES or not index.isdigit():
        raise KeyError(f"not a procedural object id: {object_id!r}")
    return instance_spec(family, int(index), seed, test_families, fractions)
