"""``POST /v1/wholebody`` at submit time: validation (422 with the field), reachability, checkpoints (503),
Idempotency-Key, the queue limit (429), cancelling a queued job, and the scene-file routes' errors.

No worker runs here (``workers=0``), so every accepted job stays queued; running jobs are in test_wholebody_e2e.py.
"""

from __future__ import annotations

import gc
import json
import weakref
from pathlib import Path

import numpy as np
import pytest

from service.procedural import scenes
from service.schemas.wholebody import WholeBodyRequest
from service.usecases.packed_mesh import unpack_mesh
from service.usecases.wholebody import STORED_FORMAT, wholebody_scene
from tests.helpers.checkpoints import random_checkpoints
from tests.helpers.clients import error, make_client, mesh_json, set_field
from tests.helpers.paths import ROOT

SHELF = json.loads((ROOT / "openapi/examples/reaching_field_shelf.json").read_text())
REQUEST = {"object": SHELF["object"], "receptacle": SHELF["receptacle"], "hand": "right", "num_samples": 1,
           "seed": 3, "optimization": {"profile": "fast", "max_iterations": 40}}


@pytest.fixture(scope="module")
def checkpoint_dir(tmp_path_factory) -> Path:
    """Randomly initialised networks in the shipped layouts: real checkpoint files (submission only checks them)."""
    return random_checkpoints(tmp_path_factory.mktemp("checkpoints"))


@pytest.fixture(scope="module")
def client(checkpoint_dir):
    with make_client(checkpoint_dir=checkpoint_dir, queue_limit=64) as c:
        yield c


def test_submit_answers_202_with_location_and_a_queued_job(client):
    r = client.post("/v1/wholebody", json=REQUEST)
    assert r.status_code == 202, r.text
    body = r.json()
    assert set(body) == {"job_id", "status", "links"} and body["status"] == "queued"
    assert r.headers["location"] == body["links"]["self"] == f"/v1/jobs/{body['job_id']}"
    job = client.get(body["links"]["self"]).json()
    assert job["kind"] == "wholebody" and job["status"] == "queued" and job["result"] is None
    assert job["created_at"].endswith("Z") and job["started_at"] is None
    assert client.post("/wholebody", json={**REQUEST, "seed": 4}).status_code == 202  # unversioned alias
    client.delete(body["links"]["self"])


def test_the_bundled_example_is_a_valid_reachable_request(client):
    example = json.loads((ROOT / "openapi/examples/wholebody_shelf.json").read_text())
    assert example["object"]["mesh"]["format"] == "ply"  # binary PLY, as the README recommends for big meshes
    r = client.post("/v1/wholebody", json=example)
    assert r.status_code == 202, r.text
    client.delete(r.headers["location"])


BAD = [
    ("missing receptacle", lambda b: b.pop("receptacle"), "invalid_request", "receptacle"),
    ("bad hand", set_field("hand", "both"), "invalid_request", "hand"),
    ("zero samples", set_field("num_samples", 0), "invalid_request", "num_samples"),
    ("too many samples", set_field("num_samples", 17), "too_many_samples", "num_samples"),
    ("nine betas", set_field("betas", [0.0] * 9), "invalid_request", "betas"),
    ("huge beta", set_field("betas", [0.0] * 9 + [40.0]), "invalid_request", "betas"),
    ("unknown gender", set_field("gender", "robot"), "invalid_request", "gender"),
    ("unknown profile", set_field("optimization.profile", "slow"), "invalid_request", "optimization.profile"),
    ("zero iterations", set_field("optimization.max_iterations", 0), "invalid_request", "optimization.max_iterations"),
    ("wait too long", set_field("wait_s", 3600), "invalid_request", "wait_s"),
    ("unknown field", set_field("colour", "red"), "invalid_request", "colour"),
    ("non-finite vertex", set_field("object.mesh.vertices.3", [0.0, float("nan"), 0.0]), "non_finite",
     "object.mesh.vertices[3]"),
    ("face index out of range", set_field("receptacle.mesh.faces.2", [0, 1, 100000]), "face_index_out_of_range",
     "receptacle.mesh.faces[2]"),
    ("object in millimetres", set_field("object.mesh", mesh_json(scenes.cup(40.0, 100.0))), "implausible_scale",
     "object.mesh"),
    ("not a rotation", set_field("object.pose.rotation", [[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "invalid_pose",
     "object.pose.rotation"),
    ("degenerate obstacle",
     set_field("obstacles", [{"vertices": [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "faces": [[0, 1, 2]]}]),
     "degenerate_mesh", "obstacles[0]"),
    ("undecodable receptacle", set_field("receptacle.mesh", {"data": "@@@@ not base64", "format": "ply"}),
     "undecodable_mesh", "receptacle.mesh.data"),
    ("closed box around the object", set_field("obstacles", [mesh_json(scenes.box((0.4, 0.4, 0.4), (0, -0.05, 0.95)))]),
     "unreachable", None),
]


@pytest.mark.parametrize(("name", "mutate", "code", "field"), BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_refused_at_submit_and_queues_nothing(client, name, mutate, code, field):
    before = len(client.get("/v1/jobs?limit=500").json()["jobs"])
    body = json.dumps(_mutated(mutate))  # json.dumps writes NaN/Infinity literals, as sloppy clients do
    err = error(client.post("/v1/wholebody", content=body, headers={"content-type": "application/json"}), 422, code,
                field)
    if code == "unreachable":
        assert err["details"]["filter"] == "arm_direction"
    assert len(client.get("/v1/jobs?limit=500").json()["jobs"]) == before


def _mutated(mutate) -> dict:
    body = json.loads(json.dumps(REQUEST))
    mutate(body)
    return body


def test_malformed_json_is_400(client):
    error(client.post("/v1/wholebody", content=b'{"object": [', headers={"content-type": "application/json"}), 400,
          "malformed_json")


def test_a_missing_checkpoint_is_503_before_anything_is_queued(tmp_path):
    with make_client(checkpoint_dir=tmp_path) as c:
        err = error(c.post("/v1/wholebody", json=REQUEST), 503, "model_unavailable")
        assert err["details"]["network"] in ("cgrasp", "refinenet", "creach")
        assert c.get("/v1/jobs").json()["jobs"] == []


def test_idempotency_key_same_request_same_job_other_request_409(client):
    h = {"Idempotency-Key": "shelf-order-1"}
    a = client.post("/v1/wholebody", json=REQUEST, headers=h)
    b = client.post("/v1/wholebody", json={**REQUEST, "wait_s": 0.2}, headers=h)  # wait_s is not part of the job
    assert a.status_code == b.status_code == 202
    assert a.json()["job_id"] == b.json()["job_id"] and b.headers["idempotent-replayed"] == "true"
    assert "idempotent-replayed" not in a.headers
    c = client.post("/v1/wholebody", json={**REQUEST, "hand": "left"}, headers=h)
    error(c, 409, "idempotency_conflict")
    other = client.post("/v1/wholebody", json=REQUEST, headers={"Idempotency-Key": "shelf-order-2"})
    assert other.json()["job_id"] != a.json()["job_id"]
    for job_id in (a.json()["job_id"], other.json()["job_id"]):
        client.delete(f"/v1/jobs/{job_id}")


def test_an_idempotent_replay_compares_the_request_not_its_json_text(client):
    h = {"Idempotency-Key": "shelf-order-3"}
    a = client.post("/v1/wholebody", json=REQUEST, headers=h)
    spelled_out = {"optimization": REQUEST["optimization"], "gender": "neutral", "obstacles": [],
                   **{k: v for k, v in reversed(REQUEST.items()) if k != "optimization"}}
    text = json.dumps(spelled_out, indent=2).replace(": 3,", ": 3.0,", 1)  # the seed as 3.0, keys reordered
    b = client.post("/v1/wholebody", content=text, headers={**h, "content-type": "application/json"})
    assert b.status_code == 202 and b.json()["job_id"] == a.json()["job_id"], b.text
    moved = json.loads(json.dumps(REQUEST))
    moved["receptacle"]["mesh"]["vertices"][0][0] += 1e-9  # one coordinate: another receptacle
    error(client.post("/v1/wholebody", json=moved, headers=h), 409, "idempotency_conflict")
    client.delete(f"/v1/jobs/{a.json()['job_id']}")


def test_the_job_stores_the_validated_meshes_and_the_worker_reads_them_without_validating(client, monkeypatch):
    r = client.post("/v1/wholebody", json={**REQUEST, "seed": 21, "wait_s": 0.0})
    stored = client.app.state.jobs.get(r.json()["job_id"]).request
    client.delete(r.headers["location"])
    assert stored["stored_format"] == STORED_FORMAT and "wait_s" not in stored and stored["seed"] == 21
    for field in ("object", "receptacle"):
        v, f = unpack_mesh(stored[field]["mesh"])  # the parsed values themselves
        assert np.array_equal(v, np.asarray(REQUEST[field]["mesh"]["vertices"], dtype=np.float64))
        assert np.array_equal(f, np.asarray(REQUEST[field]["mesh"]["faces"]))
    as_sent = dict(REQUEST)  # what a service before the packed layout stored
    again = wholebody_scene(as_sent)  # (validated, as it was then)

    def refuse(*args, **kwargs):
        raise AssertionError("the stored request was validated again")

    monkeypatch.setattr(WholeBodyRequest, "model_validate", refuse)
    scene = wholebody_scene(stored)
    for a, b in ((scene.object, again.object), (scene.receptacle, again.receptacle)):
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert scene.request["hand"] == "right" and scene.request["optimization"]["max_iterations"] == 40


def test_a_worker_repairs_a_receptacle_once_while_something_holds_it(client):
    r = client.post("/v1/wholebody", json={**REQUEST, "seed": 22})
    stored = client.app.state.jobs.get(r.json()["job_id"]).request
    client.delete(r.headers["location"])
    kept = weakref.WeakValueDictionary()  # as a worker's bundle.scene_meshes: its cached scenes hold the meshes
    first = wholebody_scene(stored, repaired=kept)
    again = wholebody_scene(stored, repaired=kept)
    assert again.receptacle is first.receptacle and len(kept) == 1
    fresh = wholebody_scene(stored).receptacle
    assert fresh is not first.receptacle
    assert np.array_equal(fresh.vertices, first.receptacle.vertices) and np.array_equal(fresh.faces,
                                                                                        first.receptacle.faces)
    del first, again
    gc.collect()
    assert len(kept) == 0  # nothing holds it any more: it went


def test_a_restarted_worker_loads_the_repaired_receptacle_from_the_disk_cache(client, tmp_path):
    from service.core.cache import DiskCache

    r = client.post("/v1/wholebody", json={**REQUEST, "seed": 23})
    stored = client.app.state.jobs.get(r.json()["job_id"]).request
    client.delete(r.headers["location"])
    store = DiskCache(tmp_path)
    built = wholebody_scene(stored, repaired={}, store=store).receptacle
    assert (store.hits, store.misses) == (0, 1)
    other = DiskCache(tmp_path)  # another process: its own memory, the same folder
    loaded = wholebody_scene(stored, repaired={}, store=other).receptacle
    assert (other.hits, other.misses) == (1, 0)
    fresh = wholebody_scene(stored).receptacle
    assert loaded is not built
    for mesh in (loaded, built):
        assert np.array_equal(mesh.vertices, fresh.vertices) and np.array_equal(mesh.faces, fresh.faces)


def test_wait_s_on_a_job_that_cannot_finish_returns_202_after_waiting(client):
    r = client.post("/v1/wholebody", json={**REQUEST, "seed": 11, "wait_s": 0.5})
    assert r.status_code == 202 and r.json()["status"] == "queued"
    client.delete(r.headers["location"])


def test_cancel_a_queued_job_at_once_then_its_scene_is_409(client):
    job_id = client.post("/v1/wholebody", json={**REQUEST, "seed": 5}).json()["job_id"]
    error(client.get(f"/v1/jobs/{job_id}/scene.glb"), 409, "job_not_succeeded")
    error(client.get(f"/v1/jobs/{job_id}/preview.png"), 409, "job_not_succeeded")
    r = client.delete(f"/v1/jobs/{job_id}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled" and r.json()["finished_at"]
    assert client.get(f"/v1/jobs/{job_id}").json()["status"] == "cancelled"
    error(client.delete(f"/v1/jobs/{job_id}"), 409, "job_finished")
    err = error(client.get(f"/v1/jobs/{job_id}/scene.glb?sample=0"), 409, "job_not_succeeded")
    assert err["details"]["status"] == "cancelled"


def test_scene_routes_of_an_unknown_job_are_404(client):
    error(client.get("/v1/jobs/nope/scene.glb"), 404, "job_not_found")
    error(client.get("/v1/jobs/nope/preview.png"), 404, "job_not_found")
    error(client.get("/v1/jobs/nope/scene.glb?sample=-1"), 422, "invalid_request", "query.sample")


def test_a_full_queue_is_429_with_retry_after(checkpoint_dir):
    with make_client(checkpoint_dir=checkpoint_dir, queue_limit=3) as c:
        codes = [c.post("/v1/wholebody", json={**REQUEST, "seed": s}) for s in range(4)]
        assert [r.status_code for r in codes] == [202, 202, 202, 429]
        err = error(codes[-1], 429, "queue_full")
        assert err["details"]["limit"] == 3 and int(codes[-1].headers["retry-after"]) >= 1
        c.delete(codes[0].headers["location"])  # a cancelled job frees its place
        assert c.post("/v1/wholebody", json={**REQUEST, "seed": 9}).status_code == 202


def test_openapi_documents_the_routes(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert {"/v1/wholebody", "/v1/jobs/{job_id}/scene.glb", "/v1/jobs/{job_id}/preview.png"} <= set(paths)
    assert "/wholebody" not in paths
    post = paths["/v1/wholebody"]["post"]
    assert {"202", "200", "409", "422", "429", "503"} <= set(post["responses"])


def test_scene_files_of_another_kind_of_job_are_409(client):
    job, _ = client.app.state.jobs.store.submit("count", {"n": 1})  # a job of another kind, straight into the store
    error(client.get(f"/v1/jobs/{job.job_id}/scene.glb"), 409, "not_a_scene_job")
    error(client.get(f"/v1/jobs/{job.job_id}/preview.png?size=8"), 422, "invalid_request", "query.size")
    client.delete(f"/v1/jobs/{job.job_id}")
