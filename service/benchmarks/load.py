"""A bounded load test against a running service: concurrent clients mixing the real endpoints for a fixed time.

Every request loop is bounded in count and time and talks only to the given base URL (loopback by default). The mix
covers the synchronous routes (reaching field, grasp, reaching body, listings, a bad input) and a bounded number of
small whole-body jobs, spread over the run, each awaited to its end. It reports status counts and latency
percentiles per request kind and every job's outcome; the caller decides what counts as failure (CI: any 5xx, any
transport error, any status a kind does not expect, any job that did not succeed).
"""

from __future__ import annotations

import json
import random
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from service.core.paths import REPO_ROOT
from service.procedural import scenes

ROOT = REPO_ROOT


@dataclass
class LoadResult:
    duration_s: float
    clients: int
    latencies_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    statuses: dict[str, dict[int, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    errors: list[str] = field(default_factory=list)
    unexpected: dict[str, dict[int, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    jobs: list[dict] = field(default_factory=list)

    @property
    def server_errors(self) -> int:
        return sum(n for by in self.statuses.values() for code, n in by.items() if code >= 500)

    @property
    def requests(self) -> int:
        return sum(n for by in self.statuses.values() for n in by.values())

    @property
    def unexpected_statuses(self) -> int:
        return sum(n for by in self.unexpected.values() for n in by.values())

    @property
    def failed_jobs(self) -> list[dict]:
        return [j for j in self.jobs if j["status"] != "succeeded"]

    @property
    def ok(self) -> bool:
        """No 5xx, no transport error, no unexpected status, every job succeeded, something was sent."""
        return bool(self.requests) and not (self.server_errors or self.errors or self.unexpected_statuses
                                            or self.failed_jobs)

    def as_dict(self) -> dict:
        out = {"duration_s": self.duration_s, "clients": self.clients, "requests": self.requests,
               "server_errors": self.server_errors, "transport_errors": len(self.errors),
               "unexpected_statuses": {k: dict(v) for k, v in self.unexpected.items()}, "jobs": self.jobs,
               "kinds": {}}
        for kind, lat in self.latencies_ms.items():
            q = np.percentile(lat, [50, 90, 99]) if lat else [float("nan")] * 3
            out["kinds"][kind] = {"n": len(lat), "p50_ms": float(q[0]), "p90_ms": float(q[1]),
                                  "p99_ms": float(q[2]), "max_ms": max(lat) if lat else float("nan"),
                                  "statuses": dict(self.statuses[kind])}
        return out


def _mesh(m) -> dict:
    return {"vertices": np.round(m.vertices, 6).tolist(), "faces": m.faces.tolist()}


# Statuses each kind may answer; anything else is a failure of the run.
EXPECTED = {"bad-input": {422}, "wholebody-submit": {202, 200}}


def request_mix() -> list[tuple[str, str, str, dict | None]]:
    """(kind, method, path, body) templates: cached and new receptacles, both hands, volumetric, grasps, reaching
    bodies, whole-body jobs, listings and a bad input."""
    example = json.loads((ROOT / "openapi/examples/reaching_field_shelf.json").read_text())
    table = scenes.table(width=1.0)
    cup = scenes.place(scenes.cup(), 0.0, -0.2, 0.75)
    table_body = {"object": {"mesh": _mesh(cup)}, "receptacle": {"mesh": _mesh(table)}, "num_samples": 8}
    bad = {**example, "object": {"mesh": {"vertices": [[0, 0, 0]], "faces": [[0, 1, 2]]}}}
    scene = {"object": example["object"], "receptacle": example["receptacle"]}
    grasp = {**scene, "hand": "right", "approach_direction": [0.0, -1.0, 0.0], "num_samples": 2}
    reach = {"target": [0.05, -0.3, 0.95], "approach_direction": [0.0, -1.0, 0.0], "hand": "right", "num_samples": 2}
    wholebody = {**scene, "hand": "right", "num_samples": 1, "optimization": {"profile": "fast", "max_iterations": 40}}
    return [
        ("reaching-field", "POST", "/v1/reaching-field", example),
        ("reaching-field", "POST", "/v1/reaching-field", {**example, "hand": "left", "num_samples": 16}),
        ("reaching-field", "POST", "/v1/reaching-field", table_body),
        ("reaching-field-volumetric", "POST", "/v1/reaching-field", {**example, "checks": "volumetric"}),
        ("reaching-field-new-receptacle", "POST", "/v1/reaching-field", None),  # built per request
        ("grasp", "POST", "/v1/grasp", grasp),
        ("grasp", "POST", "/v1/grasp", {**grasp, "hand": "left", "approach_direction": [0.6, -0.8, 0.0]}),
        ("reaching-body", "POST", "/v1/reaching-body", reach),
        ("reaching-body", "POST", "/v1/reaching-body", {**reach, "hand": "left", "target": [-0.05, -0.3, 0.6]}),
        ("wholebody-submit", "POST", "/v1/wholebody", wholebody),  # a job, followed to its end
        ("wholebody-submit", "POST", "/v1/wholebody", {**wholebody, "hand": "left"}),
        ("bad-input", "POST", "/v1/reaching-field", bad),
        ("jobs-list", "GET", "/v1/jobs?limit=5", None),
        ("models", "GET", "/v1/models", None),
        ("metrics", "GET", "/metrics", None),
    ]


def _new_receptacle(rng: random.Random) -> dict:
    """A shelf of random proportions: a cache miss every time."""
    shelf = scenes.shelf_unit(width=rng.uniform(0.6, 1.2), depth=rng.uniform(0.3, 0.5))
    cup = scenes.place(scenes.cup(), 0.0, -0.05, 0.90)
    return {"object": {"mesh": _mesh(cup)}, "receptacle": {"mesh": _mesh(shelf)}, "num_samples": 4,
            "seed": rng.randrange(2**31)}


def run_load(base_url: str = "http://127.0.0.1:8000", *, clients: int = 8, duration_s: float = 60.0,
             max_requests_per_client: int = 100_000, timeout_s: float = 60.0, seed: int = 0, max_jobs: int = 8,
             job_timeout_s: float = 180.0, poll_s: float = 0.25) -> LoadResult:
    """Run ``clients`` threads for ``duration_s`` seconds (or the request cap), each picking from the mix.

    At most ``max_jobs`` whole-body jobs are submitted, the k-th not before ``k · duration_s / (max_jobs + 1)``
    seconds, so they spread over the run; the client that submits one follows it (``GET /v1/jobs/{id}`` every
    ``poll_s``) until it ends or ``job_timeout_s`` passes, which may outlast ``duration_s``. Requests go through
    :class:`service.client.GraspClient`."""
    import httpx

    from service.client import GraspClient, GraspServiceError

    mix = request_mix()
    result = LoadResult(duration_s=duration_s, clients=clients)
    lock = threading.Lock()
    start = time.monotonic()
    stop_at = start + duration_s
    jobs_started = 0

    def take_job_slot() -> bool:
        nonlocal jobs_started
        with lock:
            due = start + jobs_started * duration_s / (max_jobs + 1)
            if jobs_started >= max_jobs or time.monotonic() < due:
                return False
            jobs_started += 1
            return True

    def record(kind: str, code: int, ms: float) -> None:
        with lock:
            result.latencies_ms[kind].append(ms)
            result.statuses[kind][code] += 1
            if code not in EXPECTED.get(kind, {200}):
                result.unexpected[kind][code] += 1

    def follow(api: GraspClient, submitted, t_submit: float) -> None:
        """Poll a submitted job to its end; record its outcome and end-to-end latency."""
        job = submitted.json()
        job_id = job["job_id"]
        deadline = time.monotonic() + job_timeout_s
        while job.get("status") not in ("succeeded", "failed", "cancelled") and time.monotonic() < deadline:
            time.sleep(poll_s)
            t = time.perf_counter()
            try:
                job = api.job(job_id).model_dump()
                code = 200
            except GraspServiceError as exc:
                code = exc.status
            except httpx.HTTPError as exc:
                with lock:
                    result.errors.append(f"job-status: {type(exc).__name__}: {exc}")
                continue
            record("job-status", code, 1000.0 * (time.perf_counter() - t))
        status = job.get("status", "lost")
        if status not in ("succeeded", "failed", "cancelled"):
            status = f"unfinished after {job_timeout_s:.0f} s ({status})"
        server_s = (job.get("result") or {}).get("timing_ms", {}).get("total", float("nan")) / 1000.0
        outcome = {"job_id": job_id, "status": status, "error": job.get("error"),
                   "end_to_end_s": time.perf_counter() - t_submit, "server_s": server_s}
        with lock:
            result.jobs.append(outcome)
            if status == "succeeded":
                result.latencies_ms["wholebody-job"].append(1000.0 * outcome["end_to_end_s"])
                result.statuses["wholebody-job"][200] += 1

    def client(i: int) -> None:
        rng = random.Random(seed * 1000 + i)
        with GraspClient(base_url, timeout=timeout_s) as api:
            for _ in range(max_requests_per_client):
                if time.monotonic() >= stop_at:
                    return
                kind, method, path, body = rng.choice(mix)
                if kind == "wholebody-submit" and not take_job_slot():
                    continue
                if kind == "reaching-field-new-receptacle":
                    body = _new_receptacle(rng)
                elif body is not None and method == "POST" and kind != "bad-input":
                    body = {**body, "seed": rng.randrange(2**31)}
                t = time.perf_counter()
                try:
                    r = api.request(method, path, json=body)
                    code = r.status_code
                except httpx.HTTPError as exc:
                    with lock:
                        result.errors.append(f"{kind}: {type(exc).__name__}: {exc}")
                    continue
                record(kind, code, 1000.0 * (time.perf_counter() - t))
                if kind == "wholebody-submit" and code in (200, 202):
                    follow(api, r, t)

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=duration_s + job_timeout_s + timeout_s + 30)
    result.duration_s = time.monotonic() - start
    return result


def format_report(result: LoadResult) -> str:
    d = result.as_dict()
    lines = [f"{d['requests']} requests from {d['clients']} clients in {d['duration_s']:.1f} s "
             f"({d['requests'] / max(d['duration_s'], 1e-9):.1f}/s); 5xx: {d['server_errors']}, "
             f"transport errors: {d['transport_errors']}", "",
             "| kind | n | p50 ms | p90 ms | p99 ms | max ms | statuses |", "|---|---|---|---|---|---|---|"]
    for kind, k in sorted(d["kinds"].items()):
        lines.append(f"| {kind} | {k['n']} | {k['p50_ms']:.1f} | {k['p90_ms']:.1f} | {k['p99_ms']:.1f} | "
                     f"{k['max_ms']:.1f} | {', '.join(f'{c}: {n}' for c, n in sorted(k['statuses'].items()))} |")
    if result.jobs:
        ok = [j for j in result.jobs if j["status"] == "succeeded"]
        server = [j["server_s"] for j in ok]
        lines += ["", f"whole-body jobs: {len(ok)} of {len(result.jobs)} succeeded"
                  + (f"; server time p50 {np.median(server):.2f} s, max {max(server):.2f} s; end to end p50 "
                     f"{np.median([j['end_to_end_s'] for j in ok]):.2f} s" if ok else "")]
        for j in result.failed_jobs:
            lines.append(f"job {j['job_id']}: {j['status']} {j['error'] or ''}")
    for kind, by in sorted(result.unexpected.items()):
        lines.append(f"unexpected statuses for {kind}: {dict(by)}")
    for e in result.errors[:10]:
        lines.append(f"error: {e}")
    return "\n".join(lines)
