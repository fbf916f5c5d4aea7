"""``bench cold``: whole-body jobs on receptacles the service has never seen, again, and after a restart.

A real service (``grasp-service serve``, one worker, its own data folder) is started from a checkout (this one by
default, or another, for before/after figures in one harness). After one warm-up job on a small scene, every bench
scene gets a first job (nothing cached), then repeated jobs; the service is restarted on the same data folder and
every scene gets one job again (a restarted service finds what it cached on disk, if it keeps a disk cache), then
jobs cycle over the scenes until the restarted service has run ``jobs``. Each job's wall time is submit →
succeeded as a client sees it (polling every 20 ms); the breakdown is the submission (the API's checks), the time
queued, the worker's stages, and what is left (the result's way back). Resident memory (VmRSS, and the peak VmHWM)
of the API and the worker come from ``/proc``.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import httpx
import numpy as np
import trimesh

from service.core.paths import REPO_ROOT
from service.procedural import scenes
from service.service_process import ServiceProcess

POLL_S = 0.02
JOB_TIMEOUT_S = 300.0
STAGES = ("prepare", "reaching_field", "grasp", "reach", "optimisation", "metrics")


@dataclass
class ColdScene:
    """A bench scene: an object on a receptacle with about ``faces`` faces."""

    name: str
    object: trimesh.Trimesh
    receptacle: trimesh.Trimesh

    @property
    def faces(self) -> int:
        return len(self.receptacle.faces)

    @property
    def watertight(self) -> bool:
        return bool(self.receptacle.is_watertight)


def _subdivided(mesh: trimesh.Trimesh, times: int) -> trimesh.Trimesh:
    for _ in range(times):
        mesh = mesh.subdivide()
    return mesh


def cold_scenes() -> list[ColdScene]:
    """Receptacles of about 1k, 10k and 50k faces, watertight (subdivided procedural furniture) and not (the storage
    pod: 230 separate parts, open bins), each with a cup on it."""
    cup_on_table = scenes.place(scenes.cup(), 0.0, -0.2, 0.75)
    counter, cup_on_counter = scenes.counter_with_overhang(), scenes.place(scenes.cup(), 0.0, -0.2, 0.9)
    pod = scenes.storage_pod()
    return [
        ColdScene("table_1k", cup_on_table, _subdivided(scenes.table(), 2)),
        ColdScene("counter_12k", cup_on_counter, _subdivided(counter, 4)),
        ColdScene("pod_10k", pod.object, _subdivided(pod.receptacle, 1)),
        ColdScene("counter_49k", cup_on_counter, _subdivided(counter, 5)),
        ColdScene("pod_50k", pod.object, scenes.subdivide_to(pod.receptacle, 50_000)),
    ]


def warm_up_scene() -> ColdScene:
    """A small scene outside the bench set, for the job that warms the worker's models."""
    return ColdScene("stool_warm_up", scenes.place(scenes.cup(), 0.0, 0.0, 0.25), scenes.stool())


def job_body(scene: ColdScene, seed: int) -> dict:
    """A one-sample, fast-profile whole-body request for ``scene``."""
    def mesh(m: trimesh.Trimesh) -> dict:
        return {"vertices": np.round(m.vertices, 6).tolist(), "faces": m.faces.tolist()}

    return {"object": {"mesh": mesh(scene.object)}, "receptacle": {"mesh": mesh(scene.receptacle)}, "hand": "right",
            "num_samples": 1, "seed": seed, "optimization": {"profile": "fast"}}


MAPPING_GROUPS = (("torch", "/torch/"), ("numba and llvmlite", "llvmlite"), ("numba and llvmlite", "/numba/"))


def mapped_rss_mb(pid: int) -> dict[str, float]:
    """A process's resident MiB by what is mapped (``/proc/PID/smaps``): torch's libraries, numba's and llvmlite's,
    other shared libraries, and the heap with the anonymous mappings (Python objects, arrays, tensors)."""
    out: dict[str, float] = {}
    group = "other"
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
            head = line.split(maxsplit=5)
            if len(head) >= 5 and "-" in head[0] and ":" not in head[0]:  # a mapping's header line
                path = head[5].strip() if len(head) > 5 else ""
                group = next((name for name, marker in MAPPING_GROUPS if marker in path), None) or (
                    "heap and anonymous" if path in ("", "[heap]") else
                    "other shared libraries" if ".so" in path else "other")
            elif line.startswith("Rss:"):
                out[group] = out.get(group, 0.0) + int(line.split()[1]) / 1024.0
    return out


def _mappings(service: ServiceProcess) -> dict[str, dict[str, float]]:
    worker = service.worker_pid()
    return {"api": mapped_rss_mb(service.proc.pid), "worker": mapped_rss_mb(worker) if worker else {}}


def _ts(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def run_job(client: httpx.Client, body: bytes) -> dict:
    """Submit one whole-body job and poll it to its end: wall time and its breakdown (ms)."""
    t0 = time.time()
    r = client.post("/v1/wholebody", content=body, headers={"content-type": "application/json"})
    t_submit = time.time()
    if r.status_code not in (200, 202):
        raise RuntimeError(f"submit answered {r.status_code}: {r.text[:500]}")
    job = r.json()
    while job.get("status") not in ("succeeded", "failed", "cancelled"):
        if time.time() - t0 > JOB_TIMEOUT_S:
            raise RuntimeError(f"job {job['job_id']} did not finish in {JOB_TIMEOUT_S:.0f} s")
        time.sleep(POLL_S)
        job = client.get(f"/v1/jobs/{job['job_id']}").json()
    return job_figures(job, t0, t_submit, time.time())


def job_figures(job: dict, t0: float, t_submit: float, t_end: float) -> dict:
    """A finished job's figures (ms) from its document and the client's clock (``t0`` submitted, ``t_submit`` the
    answer, ``t_end`` seen done): wall time, submission, queue (from the job's own times), the worker's time and its
    stages, the rest (the way back), the optimisation's iterations per stage and the first sample's metrics."""
    if job["status"] != "succeeded":
        raise RuntimeError(f"job {job['job_id']} {job['status']}: {job.get('error')}")
    timing = job["result"]["timing_ms"]
    started, finished = _ts(job["started_at"]), _ts(job["finished_at"])
    out = {"wall_ms": 1000.0 * (t_end - t0), "submit_ms": 1000.0 * (t_submit - t0),
           "queued_ms": 1000.0 * max(0.0, started - _ts(job["created_at"])),
           "worker_ms": 1000.0 * (finished - started),
           **{f"{k}_ms": float(timing.get(k, 0.0)) for k in STAGES}}
    out["rest_ms"] = out["wall_ms"] - out["submit_ms"] - out["queued_ms"] - out["worker_ms"]
    out["iterations"] = dict(job["result"].get("iterations") or {})
    out["metrics"] = job["result"]["samples"][0]["metrics"]
    return out


def _median_job(jobs: list[dict]) -> dict:
    keys = [k for k in jobs[0] if k.endswith("_ms")]
    return {k: statistics.median(j[k] for j in jobs) for k in keys} | {"n": len(jobs)}


def run(tree: Path = REPO_ROOT, *, repeats: int = 2, jobs: int = 50, names: tuple[str, ...] = (),
        data_dir: Path | None = None, log: Callable[[str], None] = print) -> dict:
    """The bench against the service of checkout ``tree``: per scene the first job, the median of ``repeats`` more,
    the first job after a restart; memory after warm-up and after ``jobs`` jobs of the restarted service."""
    bench_scenes = [s for s in cold_scenes() if not names or s.name in names]
    bodies = {s.name: json.dumps(job_body(s, seed=1)).encode() for s in bench_scenes}
    warm_body = json.dumps(job_body(warm_up_scene(), seed=1)).encode()
    report: dict = {"tree": str(tree), "load_avg": os.getloadavg()[0], "cpus": os.cpu_count(), "scenes": {}}
    with tempfile.TemporaryDirectory(prefix="bench-cold-") as tmp:
        folder = Path(data_dir) if data_dir else Path(tmp)
        service = ServiceProcess(folder, tree=tree, env={"GRASP_WORKERS": "1", "GRASP_TORCH_THREADS": "1"})
        report["start_s"] = service.start(300.0, wait_for_worker=True).start_s
        report["memory_after_start"] = service.memory()
        report["mappings_after_start"] = _mappings(service)
        try:
            with httpx.Client(base_url=service.base_url, timeout=120.0) as client:
                report["warm_up_job"] = run_job(client, warm_body)
                report["memory_after_warm_up"] = service.memory()
                for s in bench_scenes:
                    first = run_job(client, bodies[s.name])
                    again = [run_job(client, bodies[s.name]) for _ in range(repeats)]
                    report["scenes"][s.name] = {"faces": s.faces, "watertight": s.watertight, "first": first,
                                                "again": _median_job(again), "again_jobs": again}
                    log(f"{s.name}: first {first['wall_ms']:.0f} ms, "
                        f"again {report['scenes'][s.name]['again']['wall_ms']:.0f} ms")
                report["memory_before_restart"] = service.memory()
            service.stop(60.0)
            report["restart_s"] = service.start(300.0, wait_for_worker=True).start_s
            report["memory_after_restart"] = service.memory()
            with httpx.Client(base_url=service.base_url, timeout=120.0) as client:
                done = 0
                for s in bench_scenes:
                    report["scenes"][s.name]["after_restart"] = run_job(client, bodies[s.name])
                    done += 1
                    log(f"{s.name}: after restart {report['scenes'][s.name]['after_restart']['wall_ms']:.0f} ms")
                cycle = [bodies[s.name] for s in bench_scenes]
                more = []
                while done < jobs:
                    more.append(run_job(client, cycle[done % len(cycle)]))
                    done += 1
                report["jobs_after_restart"] = done
                report["cycled_jobs"] = _median_job(more) if more else None
                report["memory_after_jobs"] = service.memory()
                report["mappings_after_jobs"] = _mappings(service)
        finally:
            service.stop(60.0)
    report["load_avg_end"] = os.getloadavg()[0]
    return report


def format_table(report: dict) -> str:
    """Markdown: per scene the first, repeated and after-restart wall time with its stages; memory."""
    head = ("| scene | faces | watertight | job | wall ms | submit | queued | prepare | reaching field | grasp | reach "
            "| optimisation | metrics | rest |")
    lines = [head, "|" + "---|" * 14]
    for name, s in report["scenes"].items():
        for label in ("first", "again", "after_restart"):
            j = s.get(label)
            if not j:
                continue
            cells = [name, str(s["faces"]), "yes" if s["watertight"] else "no", label.replace("_", " "),
                     f"{j['wall_ms']:.0f}"] + [f"{j[k]:.0f}" for k in ("submit_ms", "queued_ms", "prepare_ms",
                                                                       "reaching_field_ms", "grasp_ms", "reach_ms",
                                                                       "optimisation_ms", "metrics_ms", "rest_ms")]
            lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("| memory (MiB) | API rss | API peak | worker rss | worker peak |")
    lines.append("|---|---|---|---|---|")
    for key in ("memory_after_start", "memory_after_warm_up", "memory_before_restart", "memory_after_restart",
                "memory_after_jobs"):
        m = report.get(key)
        if m:
            lines.append(f"| {key.removeprefix('memory_').replace('_', ' ')} | {m['api']['rss_mb']:.0f} | "
                         f"{m['api']['peak_rss_mb']:.0f} | {m['worker']['rss_mb']:.0f} | "
                         f"{m['worker']['peak_rss_mb']:.0f} |")
    for key in ("mappings_after_start", "mappings_after_jobs"):
        for proc, groups in report.get(key, {}).items():
            if groups:
                cells = ", ".join(f"{name} {mb:.0f}" for name, mb in sorted(groups.items(), key=lambda g: -g[1])
                                  if mb >= 0.5)
                lines.append(f"- {proc} {key.removeprefix('mappings_').replace('_', ' ')} (MiB resident): {cells}")
    lines.append("")
    lines.append(f"service start {report['start_s']:.1f} s, restart {report['restart_s']:.1f} s; "
                 f"{report['jobs_after_restart']} jobs after the restart; load average {report['load_avg']:.2f} → "
                 f"{report['load_avg_end']:.2f} on {report['cpus']} CPUs")
    return "\n".join(lines)
