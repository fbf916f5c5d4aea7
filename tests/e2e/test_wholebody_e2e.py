"""Whole-body jobs against a real `grasp-service serve` process: submit, progress events, success; the returned
SMPL-X parameters posed with the `smplx` library; scene files; cancel while queued and while running; idempotent
resubmission; SIGKILL of the service mid-job and a restart on the same data directory; a short load run."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
import time
import warnings

import httpx
import numpy as np
import pytest
import smplx
import torch
import trimesh

from service.core.bundle import network_path
from service.core.export import load_glb_parts
from service.core.render import decode_png
from service.core.wholebody.optimise import STEP_OUT_M
from service.schemas.wholebody import WholeBodyResult
from service.settings import Settings
from service.usecases.wholebody import NETWORKS_USED
from tests.helpers.paths import ROOT
from tests.helpers.processes import ServiceProcess

STANDIN = ROOT / "models/bodies/standin"
EXAMPLE = json.loads((ROOT / "openapi/examples/wholebody_shelf.json").read_text())  # the demo's mug on a shelf
SMALL = {**EXAMPLE, "optimization": {"profile": "fast", "max_iterations": 60}}
LONG = {**SMALL, "optimization": {"profile": "paper"}}  # minutes: only ever cancelled here
FINAL = ("succeeded", "failed", "cancelled")

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.skipif(not all(network_path(n, Settings().model_dir)[0].is_file() for n in NETWORKS_USED),
                       reason="needs the cgrasp, refinenet and creach checkpoints (shipped, or in GRASP_MODEL_DIR)"),
]


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    env = {"GRASP_WORKERS": "1", "GRASP_JOB_HEARTBEAT_TIMEOUT_S": "10"}
    with ServiceProcess(tmp_path_factory.mktemp("wholebody-e2e"), env=env) as s:
        yield s


@pytest.fixture(scope="module")
def http(service):
    with httpx.Client(base_url=service.base_url, timeout=60) as c:
        yield c


def wait_status(http, job_id: str, statuses, timeout_s: float = 240.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = http.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in statuses:
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} is still {job['status']} after {timeout_s:.0f} s")


def read_events(http, job_id: str) -> list[tuple[str, dict]]:
    events, name = [], None
    with http.stream("GET", f"/v1/jobs/{job_id}/events", timeout=300) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("event:"):
                name = line.split(":", 1)[1].strip()
            elif line.startswith("data:"):
                events.append((name, json.loads(line.split(":", 1)[1])))
    return events


def pose_smplx(params: dict) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and joints of the returned parameters, posed by the smplx library on the shipped body files."""
    assert params["body_model"].startswith("standin-")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = smplx.create(str(STANDIN), model_type="smplx", gender=params["gender"], num_betas=10, ext="npz",
                             use_pca=False, flat_hand_mean=True, num_expression_coeffs=10)
    t = {k: torch.tensor([params[k]], dtype=torch.float32) for k in
         ("betas", "global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose",
          "reye_pose", "expression", "transl")}
    with torch.no_grad():
        out = model(**t)
    return out.vertices[0].numpy().astype(np.float64), out.joints[0].numpy().astype(np.float64)


def object_mesh(request: dict) -> trimesh.Trimesh:
    """The request's object (base64 PLY, already in the world frame)."""
    m = request["object"]["mesh"]
    return trimesh.load(io.BytesIO(base64.b64decode(m["data"])), file_type=m["format"], process=False)


def distances_near(mesh: trimesh.Trimesh, points: np.ndarray, margin: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """(indices, unsigned distances to ``mesh``) of the points within ``margin`` of its bounding box."""
    lo, hi = mesh.bounds
    idx = np.flatnonzero(np.all((points > lo - margin) & (points < hi + margin), axis=1))
    return idx, trimesh.proximity.closest_point(mesh, points[idx])[1] if len(idx) else np.zeros(0)


@pytest.fixture(scope="module")
def finished(http):
    """One small job, submitted with an Idempotency-Key and followed over server-sent events."""
    r = http.post("/v1/wholebody", json={**SMALL, "seed": 1}, headers={"Idempotency-Key": "e2e-small"})
    assert r.status_code == 202, r.text
    job_id = r.json()["job_id"]
    events = read_events(http, job_id)
    return job_id, events, http.get(f"/v1/jobs/{job_id}").json()


def test_job_streams_progress_and_succeeds(finished):
    _, events, job = finished
    assert job["status"] == "succeeded", job["error"]
    names = [e for e, _ in events]
    assert names[-1] == "status" and names.count("status") == 1 and events[-1][1]["status"] == "succeeded"
    progress = [d["progress"] for e, d in events if e == "progress"]
    assert len(progress) >= 3
    assert len({p["stage"] for p in progress}) >= 2  # several pipeline stages were reported
    assert all(0.0 <= p["fraction"] <= 1.0 for p in progress)
    assert job["started_at"] and job["finished_at"] and job["created_at"] <= job["started_at"] <= job["finished_at"]
    result = job["result"]
    WholeBodyResult.model_validate(result)  # the documented shape
    assert len(result["samples"]) == 1 and result["seed"] == 1
    assert "metrics_before_contact" not in result["samples"][0]  # evals measure stage 2, jobs measure once
    assert result["samples"][0]["stepped_out_m"] in (0.0, *STEP_OUT_M)  # how far the start body was moved out
    assert {m["kind"] for m in result["models"]} >= {"network"}


def test_returned_body_grasps_the_object_and_stands_on_the_floor(finished):
    _, _, job = finished
    sample = job["result"]["samples"][0]
    verts, joints = pose_smplx(sample["smplx"])
    obj = object_mesh(SMALL)
    idx, dist = distances_near(obj, verts)
    assert len(idx), "no body vertex within 5 cm of the object"
    nearest = int(idx[np.argmin(dist)])
    assert dist.min() <= 0.01, f"the body is {100 * dist.min():.1f} cm from the object"
    wrist = joints[21 if SMALL["hand"] == "right" else 20]
    other = joints[20 if SMALL["hand"] == "right" else 21]
    assert np.linalg.norm(verts[nearest] - wrist) < 0.2 < np.linalg.norm(verts[nearest] - other)  # that hand
    assert abs(verts[:, 2].min()) <= 0.02, f"lowest vertex at z = {verts[:, 2].min():.3f} m"
    approach = np.asarray(sample["approach_direction"])
    assert np.linalg.norm(approach) == pytest.approx(1.0, abs=1e-6) and approach[1] < 0  # out of the shelf front
    m = sample["metrics"]
    assert m["lowest_vertex_z_m"] == pytest.approx(verts[:, 2].min(), abs=5e-3)


def test_scene_files(finished, http):
    job_id, _, _ = finished
    r = http.get(f"/v1/jobs/{job_id}/scene.glb?sample=0")
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
    parts = load_glb_parts(r.content)
    assert len(parts) == 4 and {"object", "receptacle"} <= set(parts)
    obj = object_mesh(SMALL)
    assert np.allclose(parts["object"].bounds, obj.bounds, atol=1e-4)  # world frame, as requested
    body = next(p for name, p in parts.items() if "body" in name)
    assert len(body.vertices) > 5000
    r = http.get(f"/v1/jobs/{job_id}/preview.png?sample=0&size=160")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = decode_png(r.content)
    assert img.shape == (160, 800, 3) and (img < 200).any(axis=2).mean() > 0.05  # three views + two close-ups
    r = http.get(f"/v1/jobs/{job_id}/scene.glb?sample=1")
    assert r.status_code == 404 and r.json()["error"]["code"] == "sample_not_found"


def test_idempotent_resubmission_returns_the_finished_job(finished, http):
    job_id, _, _ = finished
    r = http.post("/v1/wholebody", json={**SMALL, "seed": 1}, headers={"Idempotency-Key": "e2e-small"})
    assert r.status_code == 200 and r.headers["idempotent-replayed"] == "true"
    assert r.json()["job_id"] == job_id and r.json()["result"]["samples"]
    r = http.post("/v1/wholebody", json={**SMALL, "seed": 2}, headers={"Idempotency-Key": "e2e-small"})
    assert r.status_code == 409 and r.json()["error"]["code"] == "idempotency_conflict"


def test_wait_s_answers_200_with_the_finished_job(http, finished):
    body = {**SMALL, "seed": 3, "optimization": {"profile": "fast", "max_iterations": 30}, "wait_s": 60}
    r = http.post("/v1/wholebody", json=body, timeout=90)
    assert r.status_code == 200, r.text
    job = r.json()
    assert job["status"] == "succeeded" and r.headers["location"] == job["links"]["self"]
    assert job["result"]["samples"][0]["smplx"]["body_model"].startswith("standin-smplx")


def test_cancel_while_running_and_while_queued(http, finished):
    running = http.post("/v1/wholebody", json={**LONG, "seed": 7}).json()["job_id"]
    queued = http.post("/v1/wholebody", json={**SMALL, "seed": 8}).json()["job_id"]  # one worker: it waits
    job = wait_status(http, running, ("running", *FINAL), timeout_s=60)
    deadline = time.monotonic() + 60
    while job["progress"]["iteration"] < 1 and job["status"] == "running" and time.monotonic() < deadline:
        time.sleep(0.1)
        job = http.get(f"/v1/jobs/{running}").json()
    assert job["status"] == "running"
    r = http.delete(f"/v1/jobs/{queued}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"  # at once
    t = time.monotonic()
    assert http.delete(f"/v1/jobs/{running}").status_code == 200
    done = wait_status(http, running, FINAL, timeout_s=30)
    assert done["status"] == "cancelled" and time.monotonic() - t < 30
    assert http.get(f"/v1/jobs/{queued}").json()["started_at"] is None  # never ran


def walkthrough_script() -> str:
    """The bash block of openapi/README.md's curl walk-through of a job."""
    text = (ROOT / "openapi/README.md").read_text()
    section = text.split("## A whole-body job with curl", 1)[1]
    return section.split("```bash\n", 1)[1].split("```", 1)[0]


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_openapi_readme_walkthrough_runs(service, finished, tmp_path):
    env = {**os.environ, "BASE": service.base_url, "EXAMPLE": str(ROOT / "openapi/examples/wholebody_shelf.json")}
    out = subprocess.run(["bash", "-euo", "pipefail", "-c", walkthrough_script()], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "event: status" in out.stdout and '"status": "succeeded"' in out.stdout
    job = json.loads((tmp_path / "job.json").read_text())
    assert job["status"] == "succeeded" and job["result"]["seed"] == 7
    assert len(load_glb_parts((tmp_path / "scene.glb").read_bytes())) == 4
    assert decode_png((tmp_path / "preview.png").read_bytes()).shape[0] == 320
    cancelled = out.stdout.strip().splitlines()[-1]
    assert json.loads(cancelled)["status"] in ("cancelled", "running")  # cancelled, or stopping at its next step


def test_a_short_load_run_has_no_errors(service, finished):
    from service.benchmarks.load import format_report, run_load

    result = run_load(service.base_url, clients=4, duration_s=6, max_jobs=1, job_timeout_s=120)
    assert result.ok, format_report(result)
    assert len(result.jobs) == 1 and result.jobs[0]["status"] == "succeeded"


def test_sigkill_mid_job_then_restart_every_job_ends(service, http, finished):
    """Last in this module: it kills the module's service and starts it again on the same data directory."""
    quick = {**SMALL, "optimization": {"profile": "fast", "max_iterations": 30}}
    # the interrupted job must still be running when the kill lands: seconds of work, not a sub-second fast job
    steady = {**SMALL, "optimization": {"profile": "paper", "max_iterations": 200}}
    ids = [http.post("/v1/wholebody", json={**req, "seed": s}).json()["job_id"]
           for req, s in ((steady, 21), (quick, 22))]
    job = wait_status(http, ids[0], ("running", *FINAL), timeout_s=120)
    assert job["status"] == "running"
    service.kill()
    service.start()
    final = {i: wait_status(http, i, FINAL, timeout_s=300) for i in ids}
    for job in final.values():
        assert job["status"] == "succeeded" or (job["status"] == "failed" and job["error"]["message"]), job
    assert final[ids[0]]["attempts"] >= 2  # the interrupted job was re-queued, not lost
