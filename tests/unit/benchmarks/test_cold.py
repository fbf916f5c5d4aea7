"""``bench cold``: its scenes (about 1k, 10k and 50k faces, watertight and not), the memory it reads and its
table. The bench itself starts services and takes minutes; `grasp-service bench cold` runs it."""

from __future__ import annotations

import os
from datetime import UTC, datetime

import pytest

from service.benchmarks.cold import cold_scenes, format_table, job_body, job_figures, mapped_rss_mb
from service.core.geometry.mesh import part_labels
from service.procedural import scenes
from service.service_process import proc_memory_mb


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
    report["mappings_after_jobs"] = {"api": {"heap and anonymous": 120.0, "torch": 0.2}, "worker": {}}
    table = format_table(report)
    assert "| pod_10k | 9608 | no | first | 10 |" in table and "| after jobs | 400 | 410 | 600 | 650 |" in table
    assert "- api after jobs (MiB resident): heap and anonymous 120" in table and "torch" not in table
    mapped = mapped_rss_mb(os.getpid())
    assert mapped["heap and anonymous"] > 0 and mapped["other shared libraries"] > 0  # numpy's, at least
    assert sum(mapped.values()) == pytest.approx(mem["rss_mb"], rel=0.2)


def test_a_jobs_figures_split_its_wall_time_into_submission_queue_worker_and_the_rest():
    t0 = datetime(2026, 12, 24, 9, 0, 0, tzinfo=UTC).timestamp()
    stamp = lambda s: datetime.fromtimestamp(t0 + s, UTC).isoformat(timespec="milliseconds").replace(  # noqa: E731
        "+00:00", "Z")  # as the job store writes them
    job = {"job_id": "j1", "status": "succeeded", "created_at": stamp(0.030), "started_at": stamp(0.130),
           "finished_at": stamp(1.330),
           "result": {"timing_ms": {"reaching_field": 400.0, "optimisation": 700.0, "total": 1190.0},
                      "iterations": {"stage1": 300, "stage2": 90, "contact": 24},
                      "samples": [{"metrics": {"touching": True}}]}}
    out = job_figures(job, t0, t0 + 0.040, t0 + 1.400)
    assert out["wall_ms"] == pytest.approx(1400.0, abs=0.01) and out["submit_ms"] == pytest.approx(40.0, abs=0.01)
    assert out["queued_ms"] == pytest.approx(100.0, abs=0.01) and out["worker_ms"] == pytest.approx(1200.0, abs=0.01)
    assert out["rest_ms"] == pytest.approx(60.0, abs=0.01)
    assert out["reaching_field_ms"] == 400.0 and out["grasp_ms"] == 0.0  # a stage the job did not report: 0
    assert out["metrics"] == {"touching": True} and out["iterations"] == {"stage1": 300, "stage2": 90, "contact": 24}
    with pytest.raises(RuntimeError, match="j1 failed"):
        job_figures(job | {"status": "failed", "error": {"code": "unreachable"}}, t0, t0, t0)


def test_the_api_start_table_has_each_mode_and_round():
    from service.benchmarks.api_start import MODES
    from service.benchmarks.api_start import format_table as api_table

    memory = {"rss_mb": 145.0, "peak_rss_mb": 150.0}
    result = {"start_s": 2.0, "memory_ready": memory, "memory_after": {"rss_mb": 600.0}, "grasp_first_ms": 1900.0,
              "grasp_second_ms": 35.0, "reaching_body_first_ms": 800.0, "reaching_body_second_ms": 50.0}
    table = api_table({"rounds": {mode: [result] for mode in MODES}})
    assert "| lazy | 2.0 | 145 | 1900 / 35 | 800 / 50 | 600 |" in table and "| preload |" in table
    assert MODES["preload"] == {"GRASP_API_PRELOAD": "true"}
