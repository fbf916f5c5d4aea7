"""ReachingField benchmark: time per field on the research notes' shelf scenes (384 and 50,001 faces).

Configurations, measured side by side in one run:
- ``cached``: the service's path — one Embree scene per receptacle (from the cache), rays batched into two casts;
- ``naive``: the reference's structure — the ray scene rebuilt for each of its 13 casts, as Open3D's code does;
- ``volumetric``: fcl body cylinders and arm capsules against the cached collision structure;
- ``body reach``: ``cached`` and the standing-place stage for the default body (``service/core/standing``), as the
  endpoint answers by default.
"""

from __future__ import annotations

import base64
import json
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from service.core.bundle import ModelBundle
from service.core.geometry.raycast import RayCaster
from service.core.geometry.scene import ObstacleScene
from service.core.reaching_field import ReachingFieldConfig, compute_reaching_field
from service.core.standing.body_reach import envelope_of, for_body
from service.core.standing.body_size import requested_size
from service.procedural import scenes

if TYPE_CHECKING:
    from service.core.reaching_field import ReachingField


class RebuildingCaster:
    """A caster that builds a fresh Embree scene for every cast (what the reference does with Open3D)."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.mesh = mesh

    def free(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        return RayCaster(self.mesh).free(origins, directions)


@dataclass
class RebuildingScene:
    mesh: trimesh.Trimesh

    def __post_init__(self) -> None:
        self.caster = RebuildingCaster(self.mesh)


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000.0 * statistics.median(times)


def time_field(obj: np.ndarray, scene: ObstacleScene, config: ReachingFieldConfig, repeats: int) -> float:
    """Median wall time of one field, in milliseconds."""
    return _median_ms(lambda: compute_reaching_field(obj, scene, "right", config), repeats)


def shelf_meshes() -> dict[str, trimesh.Trimesh]:
    """The research notes' cabinet at 384 faces (one midpoint subdivision) and at 50,001 faces."""
    base = scenes.shelf_unit()
    return {"384": base.subdivide(), "50001": scenes.subdivide_to(base, 50_001)}


def run(repeats: int = 30) -> dict:
    """Measure every configuration on both meshes and both cup placements; returns a JSON-able dict."""
    rows = []
    bundle = ModelBundle.load()
    size, envelope = requested_size(bundle), envelope_of(bundle)
    for faces, mesh in shelf_meshes().items():
        t = time.perf_counter()
        scene = ObstacleScene.from_meshes([mesh])
        embree_build = 1000.0 * (time.perf_counter() - t)
        t = time.perf_counter()
        _ = scene.collider
        fcl_build = 1000.0 * (time.perf_counter() - t)
        naive_scene = RebuildingScene(mesh)
        for on in ("mid", "top"):
            obj = scenes.shelf_scene(on).object.vertices
            rays = ReachingFieldConfig()
            naive = ReachingFieldConfig(fuse_casts=False)
            vol = ReachingFieldConfig(checks="volumetric")
            field = compute_reaching_field(obj, scene, "right", rays)
            ref = compute_reaching_field(obj, naive_scene, "right", naive)
            if not np.array_equal(field.directions, ref.directions):
                raise AssertionError("cached and naive configurations disagree")
            vfield = compute_reaching_field(obj, scene, "right", vol)

            def with_body(obj=obj, scene=scene, rays=rays):
                return for_body(compute_reaching_field(obj, scene, "right", rays), scene, obj, size, envelope)

            rows.append({
                "faces": int(faces), "scene": f"cup_{on}",
                "final_rays": len(field.directions), "final_volumetric": len(vfield.directions),
                "final_body_reach": len(with_body().directions),
                "body_reach_ms": _median_ms(with_body, repeats),
                "rays_cast": field.stats["rays_cast"], "rays_cast_naive": ref.stats["rays_cast"],
                "cached_ms": time_field(obj, scene, rays, repeats),
                "naive_ms": time_field(obj, naive_scene, naive, max(3, repeats // 5)),
                "volumetric_ms": time_field(obj, scene, vol, max(3, repeats // 3)),
                "embree_build_ms": embree_build, "fcl_build_ms": fcl_build,
            })
    for r in rows:
        r["speedup_vs_naive"] = r["naive_ms"] / r["cached_ms"]
    return {"rows": rows, "repeats": repeats, "api": api_timings(repeats)}


def api_timings(repeats: int) -> list[dict]:
    """Server-side ``timing_ms`` of ``POST /v1/reaching-field`` in-process, receptacle cached after the first call.

    Needs the dev extra (httpx, for Starlette's test client); returns [] without it.
    """
    try:
        from fastapi.testclient import TestClient
    except ImportError:  # service-only install
        return []
    from service.api.app import create_app

    out = []
    with TestClient(create_app()) as client:
        for faces, mesh in shelf_meshes().items():
            obj = scenes.shelf_scene("mid").object
            body = {"object": {"mesh": {"vertices": obj.vertices.tolist(), "faces": obj.faces.tolist()}},
                    "receptacle": {"mesh": {"vertices": mesh.vertices.tolist(), "faces": mesh.faces.tolist()}},
                    "num_samples": 1, "seed": 0}
            ply = base64.b64encode(trimesh.exchange.ply.export_ply(mesh, encoding="binary")).decode()
            for form in ("inline", "ply"):
                if form == "ply":
                    body["receptacle"]["mesh"] = {"data": ply, "format": "ply"}
                out.append(_api_row(client, body, int(faces), form, repeats))
    return out


def _api_row(client, body: dict, faces: int, form: str, repeats: int) -> dict:
    payload = json.dumps(body).encode()
    first = client.post("/v1/reaching-field", content=payload,
                        headers={"content-type": "application/json"}).json()["timing_ms"]
    totals, fields, walls = [], [], []
    for _ in range(max(5, repeats // 3)):
        t = time.perf_counter()
        timing = client.post("/v1/reaching-field", content=payload,
                             headers={"content-type": "application/json"}).json()["timing_ms"]
        walls.append(1000.0 * (time.perf_counter() - t))
        totals.append(timing["total"])
        fields.append(timing["field"])
    return {"faces": faces, "receptacle_as": form, "payload_bytes": len(payload), "first_total_ms": first["total"],
            "total_ms": statistics.median(totals), "field_ms": statistics.median(fields),
            "roundtrip_ms": statistics.median(walls)}


def format_table(results: dict) -> str:
    head = ("| faces | scene | final dirs (rays / vol. / body reach) | rays cast (ours / naive) | cached ms | "
            "+ body reach ms | naive ms | speed-up | volumetric ms | Embree build ms | fcl build ms |")
    lines = [head, "|" + "---|" * 11]
    for r in results["rows"]:
        lines.append(
            f"| {r['faces']} | {r['scene']} | {r['final_rays']} / {r['final_volumetric']} / "
            f"{r.get('final_body_reach', '–')} | {r['rays_cast']} / {r['rays_cast_naive']} | {r['cached_ms']:.2f} | "
            f"{r.get('body_reach_ms', float('nan')):.2f} | {r['naive_ms']:.1f} | "
            f"{r['speedup_vs_naive']:.0f}x | {r['volumetric_ms']:.1f} | {r['embree_build_ms']:.1f} | "
            f"{r['fcl_build_ms']:.1f} |"
        )
    lines.append(f"(median of {results['repeats']} fields per configuration; naive and volumetric fewer; "
                 "times are per field with the receptacle's structures built and cached; body reach: the field and "
                 "the default body's standing places)")
    if results.get("api"):
        lines += ["", "POST /v1/reaching-field in-process (cup_mid, rays, the default body's standing places):", "",
                  "| faces | receptacle sent as | JSON bytes | first call total ms | server total ms | "
                  "of which field ms | round trip ms (incl. JSON parsing, validation) |", "|" + "---|" * 7]
        for a in results["api"]:
            lines.append(f"| {a['faces']} | {a['receptacle_as']} | {a['payload_bytes']} | {a['first_total_ms']:.1f} | "
                         f"{a['total_ms']:.2f} | "
                         f"{a['field_ms']:.2f} | {a['roundtrip_ms']:.1f} |")
    return "\n".join(lines)


def _stick(start: np.ndarray, end: np.ndarray, radius: float) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=radius, segment=np.stack([start, end]), sections=6)


def field_preview_meshes(field: ReachingField, obj: trimesh.Trimesh, receptacle: trimesh.Trimesh,
                         length: float = 0.45) -> list:
    """Meshes that show a field: object, receptacle, one stick per direction (red = likely, yellow = unlikely)
    and green discs at the standing places of the directions' floor projections."""
    from service.core.render import PALETTE, MeshItem

    items = [MeshItem(receptacle.vertices, receptacle.faces, PALETTE["receptacle"]),
             MeshItem(obj.vertices, obj.faces, PALETTE["object"])]
    p = field.probabilities / field.probabilities.max()
    for d, w in zip(field.directions, p, strict=True):
        s = _stick(field.centre + 0.05 * d, field.centre + length * d, 0.004)
        items.append(MeshItem(s.vertices, s.faces, (0.95, 0.85 - 0.75 * w, 0.1)))
    for h in np.unique(np.round(field.horizontal_directions, 6), axis=0):
        spot = field.centre + 0.6 * h
        disc = trimesh.creation.cylinder(radius=0.025, height=0.004, sections=10)
        disc.apply_translation((spot[0], spot[1], 0.002))
        items.append(MeshItem(disc.vertices, disc.faces, (0.2, 0.7, 0.3)))
    return items


def render_previews(out_dir: str | Path) -> list[Path]:
    """PNG previews of fields on the shelf (mid, top), an open table and an open drawer."""

    from service.core.render import render_png

    cases = {
        "shelf_mid": (scenes.shelf_scene("mid").object, scenes.shelf_unit()),
        "shelf_top": (scenes.shelf_scene("top").object, scenes.shelf_unit()),
        "table": (scenes.place(scenes.cup(), 0.0, -0.2, 0.75), scenes.table(width=1.0)),
        "drawer": (scenes.place(scenes.cup(radius=0.03, height=0.05), 0.0, -0.35, 0.42), scenes.drawer_cabinet()),
    }
    paths = []
    for name, (obj, rec) in cases.items():
        field = compute_reaching_field(obj.vertices, ObstacleScene.from_meshes([rec]), "right")
        path = Path(out_dir) / f"reaching_field_{name}.png"
        render_png(field_preview_meshes(field, obj, rec), path, up="z", size=360,
                   views=("front", "front_right", "top"))
        paths.append(path)
    return paths
