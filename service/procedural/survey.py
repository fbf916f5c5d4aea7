"""A survey of the object families: per-family generation time, validity and sizes over many instances, and a
preview grid of instances (each on a 30 cm plate, so sizes compare)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from service.procedural.objects import (
    CATALOGUES,
    FAMILIES,
    LATEST_CATALOGUE,
    SURFACE_FAMILIES,
    ObjectGenerationError,
    generate,
    list_objects,
)

PLATE_M = 0.30


def survey_families(n_per_family: int = 100, *, seed: int = 0, families: Sequence[str] | None = None,
                    catalogue: str = LATEST_CATALOGUE) -> dict:
    """Build the first ``n_per_family`` listed instances of each family (all splits) and report, per family: how
    many were valid at the first draw and in the end, the generation time (ms: median, 90th percentile, max), the
    vertex count (median, max) and the largest extent (cm: min, median, max)."""
    fams = list(CATALOGUES[catalogue] if families is None else families)
    out = {}
    for fam in fams:
        times, verts, extents, first, failures = [], [], [], 0, []
        for spec in list_objects(n_per_family, seed=seed, families=[fam]):
            t0 = time.perf_counter()
            try:
                obj = generate(spec)
            except ObjectGenerationError as exc:
                failures.append(str(exc))
                continue
            finally:
                times.append(time.perf_counter() - t0)
            first += int(obj.params.get("attempt", 0) == 0)
            verts.append(len(obj.mesh.vertices))
            extents.append(obj.extent * 100)
        ms = np.asarray(times) * 1000
        out[fam] = {
            "instances": n_per_family, "solid": fam not in SURFACE_FAMILIES, "valid_first_draw": first,
            "valid": len(verts), "failures": failures[:5],
            "ms": {"p50": round(float(np.median(ms)), 1), "p90": round(float(np.percentile(ms, 90)), 1),
                   "max": round(float(ms.max()), 1)},
            "vertices": {"p50": int(np.median(verts)), "max": int(max(verts))} if verts else {},
            "extent_cm": {"min": round(min(extents), 1), "p50": round(float(np.median(extents)), 1),
                          "max": round(max(extents), 1)} if extents else {},
        }
    return {"seed": seed, "catalogue": catalogue, "n_per_family": n_per_family, "families": out}


def render_preview(out_png: str | Path, *, per_family: int = 6, families: Sequence[str] | None = None,
                   catalogue: str = LATEST_CATALOGUE, seed: int = 0, size: int = 150,
                   families_per_row: int = 2) -> Path:
    """A PNG grid of ``per_family`` listed instances of each family (catalogue order, ``families_per_row`` families
    side by side in a row), each seen from the front right on a 30 cm plate; open surfaces in a warmer colour."""
    from service.core.render import PALETTE, MeshItem, encode_png, render_views, tile_grid

    fams = list(CATALOGUES[catalogue] if families is None else families)
    unknown = sorted(set(fams) - set(FAMILIES))
    if unknown:
        raise KeyError(f"unknown object families: {unknown}")
    plate = trimesh.creation.box([PLATE_M, PLATE_M, 0.001])
    tiles = []
    for fam in fams:
        colour = (0.85, 0.55, 0.3) if fam in SURFACE_FAMILIES else PALETTE["object"]
        for spec in list_objects(per_family, seed=seed, families=[fam]):
            mesh = generate(spec).mesh
            base = np.asarray(plate.vertices) + np.array([0.0, 0.0, float(mesh.bounds[0, 2]) - 0.0006])
            items = [MeshItem(np.asarray(mesh.vertices), np.asarray(mesh.faces), colour),
                     MeshItem(base, np.asarray(plate.faces), PALETTE["floor"])]
            tiles.append(render_views(items, views=("front_right",), size=size, up="z"))
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(encode_png(tile_grid(tiles, per_family * families_per_row)))
    return out
