"""``bench api-start``: what a fresh API process costs and what its first synchronous requests wait for, with the
inference side loaded on first use (the default) and before ``/readyz`` (``GRASP_API_PRELOAD=true``), side by side.

Each round starts ``grasp-service serve`` from a checkout with no workers (the API process alone, one torch thread),
reads its resident memory once ``/readyz`` answers (as a whole, and by mapping: torch, numba, other libraries, heap),
then times two ``/v1/grasp`` and two ``/v1/reaching-body`` requests (the bundled examples; the second of each with
another seed) as a client sees them.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import httpx

from service.benchmarks.cold import mapped_rss_mb
from service.core.paths import REPO_ROOT
from service.service_process import ServiceProcess, proc_memory_mb

MODES = {"lazy": {}, "preload": {"GRASP_API_PRELOAD": "true"}}
REQUESTS = (("grasp", "/v1/grasp", "grasp_cup.json"), ("reaching_body", "/v1/reaching-body", "reaching_body.json"))


def one_start(tree: Path, env: dict[str, str]) -> dict:
    """One fresh API process of ``tree``: its start, memory at ``/readyz``, its first and second requests (ms)."""
    with tempfile.TemporaryDirectory(prefix="bench-api-start-") as tmp:
        service = ServiceProcess(Path(tmp), tree=tree, env={"GRASP_WORKERS": "0", "GRASP_TORCH_THREADS": "1", **env})
        service.start(300.0)
        out: dict = {"start_s": service.start_s, "memory_ready": proc_memory_mb(service.proc.pid),
                     "mappings_ready": mapped_rss_mb(service.proc.pid)}
        try:
            with httpx.Client(base_url=service.base_url, timeout=300.0) as client:
                for name, path, example in REQUESTS:
                    body = json.loads((tree / "openapi" / "examples" / example).read_text())
                    for label, seed in (("first", body.get("seed", 0)), ("second", body.get("seed", 0) + 1)):
                        t0 = time.perf_counter()
                        r = client.post(path, json={**body, "seed": seed})
                        out[f"{name}_{label}_ms"] = 1000.0 * (time.perf_counter() - t0)
                        if r.status_code != 200:
                            raise RuntimeError(f"{path} answered {r.status_code}: {r.text[:300]}")
            out["memory_after"] = proc_memory_mb(service.proc.pid)
        finally:
            service.stop(60.0)
    return out


def run(tree: Path = REPO_ROOT, *, rounds: int = 2, log: Callable[[str], None] = print) -> dict:
    """``rounds`` starts in each mode, alternating lazy and preloaded."""
    report: dict = {"tree": str(tree), "rounds": {m: [] for m in MODES}}
    for _ in range(rounds):
        for mode, env in MODES.items():
            result = one_start(Path(tree), env)
            report["rounds"][mode].append(result)
            log(f"{mode}: ready in {result['start_s']:.1f} s at {result['memory_ready']['rss_mb']:.0f} MiB, first "
                f"grasp {result['grasp_first_ms']:.0f} ms")
    return report


def format_table(report: dict) -> str:
    """Markdown: per mode and round, the start, the memory at ready and after, and the requests' times."""
    lines = ["| mode | ready (s) | RSS at ready (MiB) | grasp first / second (ms) | reaching-body first / second (ms) "
             "| RSS after (MiB) |", "|---|---|---|---|---|---|"]
    for mode, results in report["rounds"].items():
        for r in results:
            lines.append(f"| {mode} | {r['start_s']:.1f} | {r['memory_ready']['rss_mb']:.0f} | "
                         f"{r['grasp_first_ms']:.0f} / {r['grasp_second_ms']:.0f} | "
                         f"{r['reaching_body_first_ms']:.0f} / {r['reaching_body_second_ms']:.0f} | "
                         f"{r['memory_after']['rss_mb']:.0f} |")
    return "\n".join(lines)
