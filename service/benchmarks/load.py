"""A bounded load test against a running service: concurrent clients mixing the real endpoints for a fixed time.

Every request loop is bounded in count and time and talks only to the given base URL (loopback by default). It
reports status counts and latency percentiles per request kind; the caller decides what counts as failure (CI:
any 5xx, any transport error).
"""

from __future__ import annotations

import json
import random
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.core import scenes

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class LoadResult:
    duration_s: float
    clients: int
    latencies_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    statuses: dict[str, dict[int, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    errors: list[str] = field(default_factory=list)

    @property
    def server_errors(self) -> int:
        return sum(n for by in self.statuses.values() for code, n in by.items() if code >= 500)

    @property
    def requests(self) -> int:
        return sum(n for by in self.statuses.values() for n in by.values())

    def as_dict(self) -> dict:
        out = {"duration_s": self.duration_s, "clients": self.clients, "requests": self.requests,
               "server_errors": self.server_errors, "transport_errors": len(self.errors), "kinds": {}}
        for kind, lat in self.latencies_ms.items():
            q = np.percentile(lat, [50, 90, 99]) if lat else [float("nan")] * 3
            out["kinds"][kind] = {"n": len(lat), "p50_ms": float(q[0]), "p90_ms": float(q[1]),
                                  "p99_ms": float(q[2]), "max_ms": max(lat) if lat else float("nan"),
                                  "statuses": dict(self.statuses[kind])}
        return out


def _mesh(m) -> dict:
    return {"vertices": np.round(m.vertices, 6).tolist(), "faces": m.faces.tolist()}


def request_mix() -> list[tuple[str, str, str, dict | None]]:
    """(kind, method, path, body) templates: cached and new receptacles, both hands, volumetric, bad input."""
    example = json.loads((ROOT / "openapi/examples/reaching_field_shelf.json").read_text())
    table = scenes.table(width=1.0)
    cup = scenes.place(scenes.cup(), 0.0, -0.2, 0.75)
    table_body = {"object": {"mesh": _mesh(cup)}, "receptacle": {"mesh": _mesh(table)}, "num_samples": 8}
    bad = {**example, "object": {"mesh": {"vertices": [[0, 0, 0]], "faces": [[0, 1, 2]]}}}
    return [
        ("reaching-field", "POST", "/v1/reaching-field", example),
        ("reaching-field", "POST", "/v1/reaching-field", {**example, "hand": "left", "num_samples": 16}),
        ("reaching-field", "POST", "/v1/reaching-field", table_body),
        ("reaching-field-volumetric", "POST", "/v1/reaching-field", {**example, "checks": "volumetric"}),
        ("reaching-field-new-receptacle", "POST", "/v1/reaching-field", None),  # built per request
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
             max_requests_per_client: int = 100_000, timeout_s: float = 60.0, seed: int = 0) -> LoadResult:
    """Run ``clients`` threads for ``duration_s`` seconds (or the request cap), each picking from the mix."""
    import httpx

    mix = request_mix()
    result = LoadResult(duration_s=duration_s, clients=clients)
    lock = threading.Lock()
    stop_at = time.monotonic() + duration_s

    def client(i: int) -> None:
        rng = random.Random(seed * 1000 + i)
        with httpx.Client(base_url=base_url, timeout=timeout_s) as http:
            for _ in range(max_requests_per_client):
                if time.monotonic() >= stop_at:
                    return
                kind, method, path, body = rng.choice(mix)
                if kind == "reaching-field-new-receptacle":
                    body = _new_receptacle(rng)
                elif body is not None and kind.startswith("reaching-field"):
                    body = {**body, "seed": rng.randrange(2**31)}
                t = time.perf_counter()
                try:
                    r = http.request(method, path, json=body)
                    code = r.status_code
                except httpx.HTTPError as exc:
                    with lock:
                        result.errors.append(f"{kind}: {type(exc).__name__}: {exc}")
                    continue
                ms = 1000.0 * (time.perf_counter() - t)
                with lock:
                    result.latencies_ms[kind].append(ms)
                    result.statuses[kind][code] += 1

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
    start = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=duration_s + timeout_s + 30)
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
    for e in result.errors[:10]:
        lines.append(f"error: {e}")
    return "\n".join(lines)
