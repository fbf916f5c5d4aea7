"""The object families added in catalogue ``v2`` (those of ``v1`` live in :mod:`service.procedural.objects`).

Each family is a seeded function ``rng → (shape, params)`` like the ``v1`` ones; ``params['kind']`` names the
sub-kind where a family has several (a turned bottle or fruit, a slab phone or book, ...).
"""

from __future__ import annotations

from service.procedural.families.assemblies import convex_union_family, figurine_family, tool_family
from service.procedural.families.boxes import handled_box_family, slab_family
from service.procedural.families.shells import SURFACE_FAMILIES, open_shell_family
from service.procedural.families.superellipsoids import superellipsoid_family
from service.procedural.families.swept import handle_family, swept_family
from service.procedural.families.turned import turned_family

NEW_FAMILIES = {
    "superellipsoid": superellipsoid_family,
    "turned": turned_family,
    "swept": swept_family,
    "handle": handle_family,
    "slab": slab_family,
    "handled_box": handled_box_family,
    "tool": tool_family,
    "figurine": figurine_family,
    "convex_union": convex_union_family,
    "open_shell": open_shell_family,
}

__all__ = ["NEW_FAMILIES", "SURFACE_FAMILIES"]
