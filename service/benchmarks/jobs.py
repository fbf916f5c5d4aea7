"""Scaling of whole-body jobs: a burst of N jobs against a running service, timed by the job records themselves.

For each worker count asked for, the benchmark starts that many `grasp-service worker` processes (Celery queue,
one pool process each, on the service's Redis), warms them with one job each, submits the burst at once and
follows every job to its end; it reports jobs per minute (first submission to last finish), p50/p95 latency
(``created_at`` → ``finished_at``), the queueing delay of the burst (``created_at`` → ``started_at``) and, with the
Redis URL, the Redis commands and Redis CPU time per job (INFO commandstats and cpu over the burst, idle workers'
polling included). Without worker counts it measures whatever workers already serve the service. Counts alternate
over ``rounds``, so that every configuration sees the same machine.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime

import numpy as np

from service.core.paths import REPO_ROOT

EXAMPLE = REPO_ROOT / "openapi/examples/wholebody_shelf.json"  # the demo scene, one sample, fast profile
FINAL = ("succeeded", "failed", "cancelled")


@dataclass
class BurstResult:
    workers: int | None
    jobs: int
    statuses: dict[str, int]
    jobs_per_min: float
    latency_s: dict[str, float]
    queueing_s: dict[str, float]
    server_s_p50: float
    redis_commands_per_job: float | None = None  # all, the benchmark's polling included
    redis_lifecycle_per_job: float | None = None  # without it: submit, delivery, run, outcome, one read
    redis_top: dict[str, float] = field(default_factory=dict)
    redis_cpu_ms_per_job: float | None = None  # Redis's own CPU time over the burst, per job (polling included)
    load_average: float = 0.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _ts(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def _quantiles(values: list[float]) -> dict[str, float]:
    q = np.percentile(values, [50, 95]) if values else [float("nan")] * 2
    return {"p50": float(q[0]), "p95": float(q[1]), "max": float(max(values)) if values else float("nan")}


def _commandstats(redis_url: str | None) -> dict[str, float] | None:
    """Redis's command counts so far, and its CPU seconds under the key ``cpu_s``."""
    if redis_url is None:
        return None
    import redis

    client = redis.Redis.from_url(redis_url)
    try:
        out = {k.removeprefix("cmdstat_"): int(v["calls"]) for k, v in client.info("commandstats").items()}
        cpu = client.info("cpu")
        return {**out, "cpu_s": float(cpu["used_cpu_user"]) + float(cpu["used_cpu_sys"])}
    finally:
        client.close()


def _submit_and_follow(http, body: dict, n: int, *, seed0: int, timeout_s: float,
                       poll_s: float) -> tuple[list[dict], int]:
    """Submit ``n`` jobs at once (distinct seeds), then follow them with one listing of the newest ``n`` per poll
    (light on the machine the workers share) and read each finished job once; the final records and the polls."""
    ids = []
    for i in range(n):
        r = http.post("/v1/wholebody", json={**body, "seed": seed0 + i})
        if r.status_code not in (200, 202):
            raise RuntimeError(f"submission answered {r.status_code}: {r.text[:300]}")
        ids.append(r.json()["job_id"])
    done: dict[str, dict] = {}
    deadline = time.monotonic() + timeout_s
    polls = 0
    while len(done) < n:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{n - len(done)} of {n} jobs unfinished after {timeout_s:.0f} s")
        listed = http.get("/v1/jobs", params={"limit": n}).json()["jobs"]  # the newest n: this burst
        polls += 1
        for job in listed:
            if job["job_id"] in ids and job["job_id"] not in done and job["status"] in FINAL:
                done[job["job_id"]] = http.get(f"/v1/jobs/{job['job_id']}").json()
        time.sleep(poll_s)
    return [done[i] for i in ids], polls


def measure_burst(url: str, *, jobs: int, body: dict | None = None, redis_url: str | None = None,
                  workers: int | None = None, seed0: int = 1000, timeout_s: float = 900.0,
                  poll_s: float = 0.5) -> BurstResult:
    """One burst of ``jobs`` whole-body jobs against the service at ``url``."""
    import httpx

    body = body or json.loads(EXAMPLE.read_text())
    with httpx.Client(base_url=url, timeout=60) as http:
        before = _commandstats(redis_url)
        records, polls = _submit_and_follow(http, body, jobs, seed0=seed0, timeout_s=timeout_s, poll_s=poll_s)
        after = _commandstats(redis_url)
    statuses: dict[str, int] = {}
    for r in records:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    ok = [r for r in records if r["status"] == "succeeded"]
    created = [_ts(r["created_at"]) for r in ok]
    started = [_ts(r["started_at"]) for r in ok]
    finished = [_ts(r["finished_at"]) for r in ok]
    span = (max(finished) - min(created)) if ok else float("nan")
    result = BurstResult(
        workers=workers, jobs=jobs, statuses=statuses, jobs_per_min=60.0 * len(ok) / span if ok else 0.0,
        latency_s=_quantiles([f - c for f, c in zip(finished, created, strict=True)]),
        queueing_s=_quantiles([s - c for s, c in zip(started, created, strict=True)]),
        server_s_p50=float(np.median([r["result"]["timing_ms"]["total"] / 1000.0 for r in ok])) if ok else 0.0,
        load_average=os.getloadavg()[0])
    if before is not None and after is not None:
        result.redis_cpu_ms_per_job = 1000.0 * (after.pop("cpu_s") - before.pop("cpu_s")) / jobs
        delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
        delta = {k: v for k, v in delta.items() if v > 0 and k != "info"}  # the benchmark's own INFO calls
        result.redis_commands_per_job = sum(delta.values()) / jobs
        # the benchmark's own following: per poll one ZREVRANGE and one HMGET per listed job
        polling = {"zrevrange": polls, "hmget": polls * jobs}
        lifecycle = {k: v - polling.get(k, 0) for k, v in delta.items()}
        result.redis_lifecycle_per_job = sum(lifecycle.values()) / jobs
        result.redis_top = {k: v / jobs for k, v in sorted(lifecycle.items(), key=lambda kv: -kv[1])[:10]}
    return result


class WorkerPool:
    """``count`` `grasp-service worker` processes (one pool process each) on ``redis_url``, ready when entered."""

    def __init__(self, redis_url: str, count: int, *, log_dir: str | None = None) -> None:
        self.redis_url, self.count, self.log_dir = redis_url, count, log_dir
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> WorkerPool:
        from service.jobs.redis_store import RedisJobStore

        store = RedisJobStore(self.redis_url)
        before = store.worker_names(within_s=3600)
        env = {**os.environ, "GRASP_QUEUE": "celery", "GRASP_REDIS_URL": self.redis_url,
               "GRASP_LOG_LEVEL": "warning"}
        for i in range(self.count):
            log_path = os.path.join(self.log_dir, f"worker{i}.log") if self.log_dir else os.devnull
            with open(log_path, "ab") as log:
                self.procs.append(subprocess.Popen(
                    [sys.executable, "-m", "service.cli", "worker", "--concurrency=1"], env=env, stdout=log,
                    stderr=subprocess.STDOUT, start_new_session=True))
        deadline = time.monotonic() + 600
        while len(store.worker_names(within_s=5) - before) < self.count:
            if time.monotonic() > deadline or any(p.poll() is not None for p in self.procs):
                self.__exit__()
                raise RuntimeError("the benchmark's workers did not come up")
            time.sleep(0.5)
        store.close()
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        self.procs = []


def _drain(redis_url: str, timeout_s: float = 600.0) -> None:
    """Wait until no job is queued or running."""
    from service.jobs.redis_store import RedisJobStore

    store = RedisJobStore(redis_url)
    deadline = time.monotonic() + timeout_s
    while (c := store.counts())["queued"] + c["running"] > 0:
        if time.monotonic() > deadline:
            raise RuntimeError(f"the queue did not drain: {c}")
        time.sleep(0.5)
    store.close()


def run_jobs_bench(url: str, *, jobs: int, redis_url: str | None = None, worker_counts: tuple[int, ...] = (),
                   rounds: int = 1, log_dir: str | None = None) -> list[BurstResult]:
    """A burst per worker count and round (counts alternating), each after one warm-up job per worker."""
    if not worker_counts:
        return [measure_burst(url, jobs=jobs, redis_url=redis_url)]
    if redis_url is None:
        raise ValueError("starting workers needs the service's Redis URL (--redis-url)")
    out = []
    for r in range(rounds):
        for count in worker_counts:
            with WorkerPool(redis_url, count, log_dir=log_dir):
                _drain(redis_url)  # jobs someone else left queued are not the burst's
                measure_burst(url, jobs=count, seed0=10 * r)  # warm: each worker builds the scene's caches
                out.append(measure_burst(url, jobs=jobs, redis_url=redis_url, workers=count, seed0=1000 + 100 * r))
    return out


def format_report(results: list[BurstResult]) -> str:
    lines = ["| workers | jobs | statuses | jobs/min | latency p50 / p95 s | queueing p50 / p95 / max s | server s p50 "
             "| Redis cmds/job (with polling) | Redis CPU ms/job | load avg |", "|---" * 10 + "|"]
    for r in results:
        cmds = (f"{r.redis_lifecycle_per_job:.0f} ({r.redis_commands_per_job:.0f})"
                if r.redis_commands_per_job is not None else "–")
        lines.append(f"| {r.workers if r.workers is not None else '(running)'} | {r.jobs} | "
                     f"{', '.join(f'{k}: {v}' for k, v in r.statuses.items())} | {r.jobs_per_min:.1f} | "
                     f"{r.latency_s['p50']:.2f} / {r.latency_s['p95']:.2f} | {r.queueing_s['p50']:.2f} / "
                     f"{r.queueing_s['p95']:.2f} / {r.queueing_s['max']:.2f} | {r.server_s_p50:.2f} | {cmds} | "
                     f"{r.redis_cpu_ms_per_job if r.redis_cpu_ms_per_job is not None else float('nan'):.2f} | "
                     f"{r.load_average:.1f} |")
    by_count: dict[int, list[float]] = {}
    for r in results:
        if r.workers is not None:
            by_count.setdefault(r.workers, []).append(r.jobs_per_min)
    if len(by_count) > 1:
        base = min(by_count)
        ref = float(np.median(by_count[base]))
        for count in sorted(by_count):
            lines.append(f"{count} worker(s): median {np.median(by_count[count]):.1f} jobs/min, "
                         f"{np.median(by_count[count]) / ref:.2f}x {base}")
    for r in results[:1]:
        if r.redis_top:
            lines.append("Redis commands per job, without the polling (first burst): "
                         + ", ".join(f"{k} {v:.1f}" for k, v in r.redis_top.items()))
    return "\n".join(lines)
