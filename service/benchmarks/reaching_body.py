"""``POST /v1/reaching-body`` benchmark: server time per request (the response's ``timing_ms.total``) for 1 and 16
bodies, with and without the correction, in-process through the real app, its ModelBundle and the shipped CReach
checkpoint. Round trips (JSON encoding, validation, transport) are reported beside the server figures, and so is
the process CPU time per request: on a shared, oversubscribed machine wall-clock times stretch with the load, CPU
time (one torch thread) is what the request costs on a free core."""

from __future__ import annotations

import statistics
import time

from service.settings import Settings

REQUEST = {"target": [0.4, 0.1, 1.0], "approach_direction": [0.0, -0.9397, 0.3420], "hand": "right"}


def run(repeats: int = 30, sizes: tuple[int, ...] = (1, 16), warmup: int = 3) -> list[dict]:
    """Median server and round-trip ms per configuration (hand alternates right/left between repeats)."""
    import tempfile

    from fastapi.testclient import TestClient

    from service.api.app import create_app

    settings = Settings(data_dir=tempfile.mkdtemp(prefix="grasp-bench-"), workers=0)
    out = []
    with TestClient(create_app(settings)) as client:
        for n in sizes:
            for correct in (True, False):
                server, trip, cpu = [], [], []
                for i in range(warmup + repeats):
                    hand = "right" if i % 2 == 0 else "left"
                    body = {**REQUEST, "hand": hand, "num_samples": n, "seed": i, "correct": correct}
                    t, c = time.perf_counter(), time.process_time()
                    r = client.post("/v1/reaching-body", json=body)
                    dt, dc = (time.perf_counter() - t) * 1000.0, (time.process_time() - c) * 1000.0
                    r.raise_for_status()
                    if i >= warmup:
                        server.append(r.json()["timing_ms"]["total"])
                        trip.append(dt)
                        cpu.append(dc)
                med = statistics.median(server)
                out.append({"bodies": n, "correct": correct, "repeats": repeats, "server_ms_median": med,
                            "server_ms_per_body": med / n, "server_ms_p90": sorted(server)[int(0.9 * len(server))],
                            "round_trip_ms_median": statistics.median(trip),
                            "process_cpu_ms_median": statistics.median(cpu),
                            "process_cpu_ms_per_body": statistics.median(cpu) / n})
    return out


def format_table(results: list[dict]) -> str:
    lines = ["| bodies | correction | server ms (median) | ms per body | server p90 ms | round trip ms | "
             "CPU ms per request | CPU ms per body |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['bodies']} | {'on' if r['correct'] else 'off'} | {r['server_ms_median']:.1f} | "
                     f"{r['server_ms_per_body']:.2f} | {r['server_ms_p90']:.1f} | {r['round_trip_ms_median']:.1f} | "
                     f"{r['process_cpu_ms_median']:.1f} | {r['process_cpu_ms_per_body']:.2f} |")
    return "\n".join(lines)
