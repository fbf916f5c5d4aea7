"""``service.client`` against a real server: every endpoint through the sync and the async client, meshes from
trimesh objects and files, waiting with progress callbacks, cancellation (a raising callback, a timeout, an explicit
cancel), the error envelope as an exception; and the README's Python example, run as written."""

from __future__ import annotations

import asyncio
import json
import os
import re
import subprocess
import sys

import pytest
import trimesh

from service.client import AsyncGraspClient, GraspClient, GraspServiceError, JobNotSucceeded, JobTimeout, mesh_in
from service.procedural import scenes
from tests.e2e.conftest import needs_checkpoints
from tests.helpers.paths import ROOT
from tests.helpers.tools import validate_gltf

pytestmark = [pytest.mark.e2e, needs_checkpoints]
QUICK = {"max_iterations": 30}
SLOW = {"profile": "paper"}  # minutes: only ever cancelled here


@pytest.fixture(scope="module")
def scene() -> scenes.Scene:
    return scenes.sample_scene()


@pytest.fixture(scope="module")
def client(served):
    with GraspClient(served.base_url, timeout=120) as c:
        yield c


def test_service_and_stage_endpoints(client, scene, tmp_path):
    assert client.healthz()["status"] == "ok" and client.readyz()["status"] == "ready"
    assert {m["id"] for m in client.models()["models"]} >= {"standin-smplx-neutral"}
    assert "# HELP" in client.metrics()
    assert "/v1/jobs/{job_id}/avatar.glb" in client.openapi()["paths"]
    path = tmp_path / "shelf.ply"
    scene.receptacle.export(path)
    field = client.reaching_field(scene.object, path, num_samples=4, seed=3)  # a trimesh and a file
    assert len(field.samples) == 4 and all(s.direction[1] < 0 for s in field.samples)
    grasps = client.grasp(scene.object, approach_direction=field.samples[0].direction, num_samples=2, seed=1)
    assert len(grasps.grasps) == 2 and grasps.grasps[0].hand == "right"
    bodies = client.reaching_body([0.05, -0.3, 0.95], [0.0, -1.0, 0.0], hand="left", num_samples=1, seed=2)
    assert len(bodies.bodies) == 1
    samples = client.samples().samples
    assert [s.name for s in samples][:1] == ["mug_on_shelf"]
    with pytest.raises(GraspServiceError) as err:
        client.sample("no-such-sample")
    assert err.value.status == 404 and err.value.code == "sample_not_found"
    with pytest.raises(GraspServiceError) as err:
        client.reaching_field({"vertices": [[0, 0, 0]], "faces": [[0, 1, 2]]})
    assert err.value.status == 422


def test_a_job_from_submission_to_scene_files(client, scene):
    events = []
    job = client.wholebody(scene.object, scene.receptacle, hand="left", seed=5, on_progress=events.append, **QUICK)
    assert job.status == "succeeded" and job.result.samples[0].mano.side == "left"
    assert events[-1].event == "status" and any(e.progress and e.progress.stage for e in events[:-1])
    assert client.job(job.job_id).result.seed == 5
    assert any(j.job_id == job.job_id for j in client.jobs(status="succeeded", limit=20).jobs)
    assert client.scene_glb(job.job_id)[:4] == b"glTF" and client.scene_glb(job.job_id, rigged=True)[:4] == b"glTF"
    assert client.avatar_glb(job.job_id, influences=4)[:4] == b"glTF"
    assert client.preview_png(job.job_id, size=64)[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(GraspServiceError) as err:
        client.avatar_glb(job.job_id, sample=3)
    assert err.value.status == 404 and err.value.code == "sample_not_found"
    with pytest.raises(GraspServiceError) as err:
        client.cancel(job.job_id)
    assert err.value.status == 409


def test_waiting_cancels_a_job_when_the_callback_raises_or_time_runs_out(client, scene):
    def stop(event):
        if event.progress and event.progress.iteration >= 1:
            raise KeyboardInterrupt

    accepted = client.submit_wholebody(scene.object, scene.receptacle, seed=8, **SLOW)
    with pytest.raises(KeyboardInterrupt):
        client.wait(accepted.job_id, on_progress=stop, timeout_s=120)
    accepted2 = client.submit_wholebody(scene.object, scene.receptacle, seed=9, **SLOW)
    with pytest.raises(JobTimeout) as err:
        client.wait(accepted2.job_id, timeout_s=2)
    assert err.value.cancelled
    for job_id in (accepted.job_id, accepted2.job_id):
        with pytest.raises(JobNotSucceeded) as ended:
            client.wait(job_id, timeout_s=120)
        assert ended.value.job.status == "cancelled"


def test_the_async_client_makes_the_same_calls(served, scene):
    async def run() -> None:
        async with AsyncGraspClient(served.base_url, timeout=120) as c:
            assert (await c.healthz())["status"] == "ok"
            field, sample = await asyncio.gather(c.reaching_field(scene.object, scene.receptacle, seed=1),
                                                 c.sample("mug_on_shelf"))
            assert len(field.samples) == 1 and sample["hand"] == "right"
            seen = []

            async def note(event) -> None:
                seen.append(event.event)

            job = await c.wait((await c.submit({**sample, "optimization": QUICK})).job_id, on_progress=note)
            assert job.status == "succeeded" and seen[-1] == "status"
            assert (await c.avatar_glb(job.job_id))[:4] == b"glTF"
            assert (await c.jobs(limit=5)).jobs
            with pytest.raises(GraspServiceError):
                await c.job("nope")

    asyncio.run(run())


def test_meshes_from_trimesh_files_and_bytes(tmp_path):
    box = trimesh.creation.box()
    path = tmp_path / "box.stl"
    box.export(path)
    assert mesh_in(path)["format"] == "stl" and mesh_in(box)["format"] == "ply"
    assert mesh_in(path.read_bytes(), "stl") == mesh_in(str(path))
    with pytest.raises(ValueError):
        mesh_in(tmp_path / "box.fbx")


def readme_python_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Python client", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_the_readme_python_example_runs_as_written(served, tmp_path):
    code = readme_python_example()
    assert "http://127.0.0.1:8000" in code
    code = code.replace("http://127.0.0.1:8000", served.base_url)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert re.search(r"succeeded", out.stdout), out.stdout
    report, = validate_gltf(tmp_path / "avatar.glb")
    assert report["errors"] == 0, report["messages"]
    result = json.loads((tmp_path / "result.json").read_text()) if (tmp_path / "result.json").exists() else None
    assert result is None or result["samples"]
