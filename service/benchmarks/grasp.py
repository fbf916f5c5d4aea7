"""``POST /v1/grasp`` benchmark: median server time for 1 and 16 grasps, with and without the polish, measured side
by side in one run through the real app (in-process ASGI client, real bundle and checkpoints).

Server time is the response's ``timing_ms.total`` (validation, object preparation from the cache, directions,
networks, polish, metrics); the round trip adds JSON encoding and decoding of the mesh. The object (a held-out
mug, about 15k faces) is sent the same way each time, so its prepared data comes from the bundle's cache after the
warm-up request, as it does for a client that grasps one object repeatedly; the first (cold) request is reported
separately.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from service.procedural.objects import generate, list_objects

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle

TARGETS_MS = {1: 50.0, 16: 250.0}  # issue #4, on a 2-core CPU machine


def bench_object() -> trimesh.Trimesh:
    """The benchmark object: the first held-out mug, standing on a table at 0.8 m."""
    spec = next(s for s in list_objects(4, seed=0) if s.split == "test" and s.family == "mug")
    mesh = generate(spec).mesh
    mesh.apply_translation([0.0, 0.0, 0.8 - mesh.bounds[0][2]])
    return mesh


def run_bench(repeats: int = 9, counts: Sequence[int] = (1, 16), bundle: ModelBundle | None = None) -> dict:
    """Median server and round-trip times per (count, polish); returns the JSON-ready report."""
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.core.bundle import ModelBundle
    from service.settings import Settings

    settings = Settings(data_dir=tempfile.mkdtemp(prefix="grasp-bench-"), workers=0)
    bundle = bundle or ModelBundle.load(torch_threads=settings.torch_threads)
    mesh = bench_object()
    body = {"object": {"mesh": {"vertices": np.asarray(mesh.vertices).tolist(),
                                "faces": np.asarray(mesh.faces).tolist()}},
            "approach_direction": [0.0, -1.0, 0.0], "seed": 0}
    out: dict = {"object_faces": len(mesh.faces), "repeats": repeats, "torch_threads": settings.torch_threads,
                 "targets_ms": {str(k): v for k, v in TARGETS_MS.items()}, "runs": []}
    with TestClient(create_app(settings, bundle=bundle)) as client:
        t = time.perf_counter()
        r = client.post("/v1/grasp", json={**body, "num_samples": 1})
        r.raise_for_status()
        out["cold_request_ms"] = {"server": r.json()["timing_ms"]["total"], "round_trip": (time.perf_counter() - t)
                                  * 1000.0}
        for n in counts:
            for polish in (False, True):
                req = {**body, "num_samples": n, "polish": polish}
                client.post("/v1/grasp", json=req).raise_for_status()  # warm-up
                server, trip, parts = [], [], []
                for _ in range(repeats):
                    t = time.perf_counter()
                    r = client.post("/v1/grasp", json=req)
                    trip.append((time.perf_counter() - t) * 1000.0)
                    r.raise_for_status()
                    server.append(r.json()["timing_ms"]["total"])
                    parts.append(r.json()["timing_ms"])
                keys = [k for k in parts[0] if k != "total"]
                target = TARGETS_MS.get(n)
                med = statistics.median(server)
                out["runs"].append({
                    "grasps": n, "polish": polish, "server_ms_median": med,
                    "round_trip_ms_median": statistics.median(trip),
                    "parts_ms_median": {k: statistics.median(p[k] for p in parts) for k in keys},
                    "target_ms": target, "meets_target": (med <= target) if target else None,
                })
    return out


def format_report(rep: dict) -> str:
    lines = [f"POST /v1/grasp, object {rep['object_faces']} faces, {rep['repeats']} repeats, "
             f"{rep['torch_threads']} torch thread(s); cold first request: server "
             f"{rep['cold_request_ms']['server']:.0f} ms",
             "| grasps | polish | server ms (median) | round trip ms | target ms | meets |",
             "|---|---|---|---|---|---|"]
    for r in rep["runs"]:
        lines.append(f"| {r['grasps']} | {'on' if r['polish'] else 'off'} | {r['server_ms_median']:.1f} | "
                     f"{r['round_trip_ms_median']:.1f} | {r['target_ms'] or '-'} | {r['meets_target']} |")
    lines.append("")
    lines.append("median parts (ms): " + "; ".join(
        f"{r['grasps']}/{'on' if r['polish'] else 'off'}: " + ", ".join(f"{k} {v:.1f}"
                                                                        for k, v in r["parts_ms_median"].items())
        for r in rep["runs"]))
    return "\n".join(lines)
