"""``bench cold``: its scenes (about 1k, 10k and 50k faces, watertight and not), the memory it reads and its
table. The bench itself starts services and takes minutes; `grasp-service bench cold` runs it."""

from __future__ import annotations

import os

from service.benchmarks.cold import cold_scenes, format_table, job_body, proc_memory_mb
from service.core.geometry.distance_field import part_labels
from service.procedural import scenes


def test_the_scenes_span_sizes_and_watertightness():
    by_name = {s.name: s for s in cold_scenes()}
    sizes = {name: s.faces for name, s in by_name.items()}
    assert sizes == {"table_1k": 960, "counter_12k": 12288, "pod_10k": 9608, "counter_49k": 49152,
                     "pod_50k": 50000}
    assert by_name["table_1k"].watertight and by_name["counter_49k"].watertight
    assert not by_name["pod_10k"].watertight and not by_name["pod_50k"].watertight
    body = job_body(by_name["table_1k"], seed=3)
    assert body["seed"] == 3 and len(body["receptacle"]["mesh"]["faces"]) == 960


def test_the_storage_pod_is_many_open_parts_with_a_free_cubby():
    pod = scenes.storage_pod()
    assert len(set(part_labels(pod.receptacle))) == 230 and not pod.receptacle.is_watertight
    lo, hi = pod.object.bounds
    assert abs(lo[2] - 0.8267) < 1e-3 and -0.5 < lo[1] < hi[1] < 0.5  # standing in a cubby's front


def test_memory_comes_from_proc_and_the_table_has_every_phase():
    mem = proc_memory_mb(os.getpid())
    assert 0 < mem["rss_mb"] <= mem["peak_rss_mb"]
    job = {k: 10.0 for k in ("wall_ms", "submit_ms", "queued_ms", "prepare_ms", "reaching_field_ms", "grasp_ms",
                             "reach_ms", "optimisation_ms", "metrics_ms", "rest_ms")}
    memory = {"api": {"rss_mb": 400.0, "peak_rss_mb": 410.0}, "worker": {"rss_mb": 600.0, "peak_rss_mb": 650.0}}
    report = {"scenes": {"pod_10k": {"faces": 9608, "watertight": False, "first": job, "again": job,
                                     "after_restart": job}},
              "memory_after_start": memory, "memory_after_jobs": memory, "start_s": 5.0, "restart_s": 4.0,
              "jobs_after_restart": 50, "load_avg": 0.5, "load_avg_end": 1.0, "cpus": 2}
    table = format_table(report)
    assert "| pod_10k | 9608 | no | first | 10 |" in table and "| after jobs | 400 | 410 | 600 | 650 |" in table
