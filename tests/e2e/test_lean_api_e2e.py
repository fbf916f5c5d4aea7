"""A real `grasp-service serve` that serves jobs holds neither torch nor numba: its job routes validate meshes and cast
rays; what its synchronous inference needs comes in with the first request that needs it, or before `/readyz` with
`GRASP_API_PRELOAD=true`. What a process loaded is read from its memory map (``/proc/PID/maps``)."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

from tests.e2e.conftest import needs_checkpoints
from tests.helpers.paths import ROOT
from tests.helpers.processes import ServiceProcess

pytestmark = pytest.mark.e2e

LIBRARIES = {"torch": "/torch/lib/libtorch", "numba": "libllvmlite"}  # numba's compiler is llvmlite's library
NO_WORKERS = {"GRASP_WORKERS": "0"}  # the API process alone: jobs stay queued


def loaded(pid: int) -> set[str]:
    """Which of :data:`LIBRARIES` the process has mapped."""
    maps = Path(f"/proc/{pid}/maps").read_text()
    return {name for name, marker in LIBRARIES.items() if marker in maps}


def example(name: str) -> dict:
    return json.loads((ROOT / "openapi" / "examples" / name).read_text())


@needs_checkpoints
def test_an_api_serving_jobs_loads_no_torch_until_a_route_runs_a_network(tmp_path):
    with ServiceProcess(tmp_path, env=NO_WORKERS) as s, httpx.Client(base_url=s.base_url, timeout=120) as c:
        assert loaded(s.proc.pid) == set()
        name = c.get("/v1/samples").json()["samples"][0]["name"]
        job = c.post("/v1/wholebody", json=c.get(f"/v1/samples/{name}").json())
        assert job.status_code == 202, job.text
        assert c.get(f"/v1/jobs/{job.json()['job_id']}").json()["status"] == "queued"
        assert c.post("/v1/reaching-field", json=example("reaching_field_shelf.json")).status_code == 200
        assert c.post("/v1/wholebody", json={"hand": "right"}).status_code == 422  # (validation: no torch either)
        assert loaded(s.proc.pid) == set()
        grasp = c.post("/v1/grasp", json=example("grasp_cup.json"))
        assert grasp.status_code == 200, grasp.text
        assert loaded(s.proc.pid) == {"torch", "numba"}
        assert c.get("/readyz").json()["status"] == "ready"


def test_preload_loads_the_inference_side_before_ready(tmp_path):
    with ServiceProcess(tmp_path, env={**NO_WORKERS, "GRASP_API_PRELOAD": "true"}) as s:
        assert loaded(s.proc.pid) == {"torch", "numba"}
