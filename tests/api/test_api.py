"""The HTTP contract: endpoints, the error model for every bad input, aliases and the checked-in OpenAPI."""

from __future__ import annotations

import base64
import copy
import json

import numpy as np
import pytest
import trimesh

from service.api.app import create_app
from service.procedural import scenes
from service.settings import Settings
from tests.helpers.clients import error, field_request, make_client, mesh_json, set_field
from tests.helpers.paths import ROOT

EXAMPLE = json.loads((ROOT / "openapi/examples/reaching_field_shelf.json").read_text())


def test_health_ready_models(client):
    assert client.get("/healthz").json()["status"] == "ok"
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["checks"]["ray_engine"] is True
    body = client.get("/v1/models").json()
    assert isinstance(body["models"], list) and body["device"] == "cpu"
    paths = [m["path"] for m in body["models"]]
    assert paths and not any(p.startswith("/") or "\\" in p for p in paths), paths  # no server layout leaks
    assert any(p.startswith("models/") for p in paths)


def test_example_scene(client):
    r = client.post("/v1/reaching-field", json=EXAMPLE)
    assert r.status_code == 200, r.text
    body = r.json()
    assert len(body["samples"]) == 5
    for s in body["samples"]:
        d, h = np.array(s["direction"]), np.array(s["horizontal_direction"])
        assert np.linalg.norm(d) == pytest.approx(1.0) and h[2] == 0.0
        assert d[1] < 0  # the shelf opens towards −y
        assert 0 < s["probability"] < 1
    assert body["stats"]["counts"]["wiggle_room"] == 106
    assert body["stats"]["seed"] == 42
    assert body["timing_ms"]["total"] >= body["timing_ms"]["field"] > 0
    assert body["field"] is None


def test_same_seed_same_answer_and_field_returned(client):
    body = {**EXAMPLE, "return_field": True, "num_samples": 20}
    a, b = client.post("/v1/reaching-field", json=body).json(), client.post("/v1/reaching-field", json=body).json()
    assert a["samples"] == b["samples"]
    c = client.post("/v1/reaching-field", json={**body, "seed": 43}).json()
    assert c["samples"] != a["samples"]
    f = a["field"]
    assert len(f["directions"]) == a["stats"]["counts"]["body_reach"] and sum(f["probabilities"]) == pytest.approx(1.0)
    assert b["stats"]["scene_cache"] == "hit"


def test_standing_places_for_the_requested_body_and_the_papers_field(client):
    paper = client.post("/v1/reaching-field", json={**EXAMPLE, "return_field": True, "body_reach": False}).json()
    assert len(paper["field"]["directions"]) == 106 and "dropped" not in paper["stats"]
    default = client.post("/v1/reaching-field", json={**EXAMPLE, "return_field": True}).json()["stats"]
    kept = default["counts"]["body_reach"]
    assert default["counts"]["wiggle_room"] == 106 and 0 < kept < 106
    assert set(default["dropped"]) == {"too_high_for_body", "too_low_balanced", "too_far_for_body"}
    assert sum(default["dropped"].values()) == 106 - kept and default["body_reach_fallback"] is False
    assert 0 <= default["body_reach_unjudged"] <= kept
    assert default["body"]["source"] == "default" and default["body"]["height_m"] == pytest.approx(1.69, abs=0.02)
    short = client.post("/v1/reaching-field", json={**EXAMPLE, "body_height_m": 1.2}).json()["stats"]
    assert short["body"]["source"] == "height" and short["body"]["height_m"] == 1.2
    tall = client.post("/v1/reaching-field", json={**EXAMPLE, "gender": "male", "betas": [2.0] + [0.0] * 9}).json()
    assert tall["stats"]["body"]["source"] == "betas" and tall["stats"]["body"]["height_m"] > 1.85
    both = client.post("/v1/reaching-field", json={**EXAMPLE, "betas": [0.0] * 10, "body_height_m": 1.7})
    error(both, 422, "invalid_request")


def test_receptacle_cache_hit_skips_the_build():
    with make_client() as c:
        r1 = c.post("/v1/reaching-field", json=EXAMPLE).json()
        r2 = c.post("/v1/reaching-field", json=EXAMPLE).json()
    assert r1["stats"]["scene_cache"] == "miss" and r2["stats"]["scene_cache"] == "hit"
    assert r2["timing_ms"]["scene"] < r1["timing_ms"]["scene"]


def test_object_repair_is_cached_by_content_and_failures_are_not():
    from service.core.cache import LRUCache
    from service.core.errors import MeshError
    from service.core.geometry.mesh import MeshLimits
    from service.schemas.common import ObjectIn
    from service.usecases.scene_input import object_from_request

    soup = scenes.cup()
    soup.unmerge_vertices()
    cache = LRUCache(4)
    first, second = (object_from_request(ObjectIn(mesh=mesh_json(soup)), limits=MeshLimits(), cache=cache)
                     for _ in range(2))
    assert second.mesh is first.mesh and cache.hits == 1
    plain = object_from_request(ObjectIn(mesh=mesh_json(soup)), limits=MeshLimits())
    assert first.repairs == plain.repairs and first.repairs.merged_vertices > 0
    assert np.array_equal(first.mesh.vertices, plain.mesh.vertices)
    flat = ObjectIn(mesh={"vertices": [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], "faces": [[0, 1, 2]]})
    for _ in range(2):
        with pytest.raises(MeshError, match="degenerate"):
            object_from_request(flat, limits=MeshLimits(), cache=cache)


def test_repairs_are_reported(client):
    shelf = scenes.shelf_unit()
    soup = shelf.copy()
    soup.unmerge_vertices()
    body = field_request(scenes.place(scenes.cup(), 0, -0.05, 0.9), soup)
    stats = client.post("/v1/reaching-field", json=body).json()["stats"]["meshes"]
    merged = shelf.copy()
    merged.merge_vertices()
    assert stats["receptacle"]["merged_vertices"] == len(soup.vertices) - len(merged.vertices)
    assert stats["receptacle"]["repaired"] is True
    assert stats["object"]["watertight"] is True and stats["object"]["repaired"] is False


def test_encoded_meshes_and_obstacles(client):
    body = copy.deepcopy(EXAMPLE)
    cup = trimesh.Trimesh(body["object"]["mesh"]["vertices"], body["object"]["mesh"]["faces"])
    body["object"]["mesh"] = {"data": base64.b64encode(cup.export(file_type="stl")).decode(), "format": "stl"}
    base = client.post("/v1/reaching-field", json=body).json()
    assert base["stats"]["counts"]["wiggle_room"] == 106
    board = scenes.box((0.3, 0.3, 0.01), (0.0, -0.3, 1.2))
    body["obstacles"] = [{"data": base64.b64encode(board.export(file_type="ply")).decode(), "format": "ply"}]
    blocked = client.post("/v1/reaching-field", json=body).json()
    assert blocked["stats"]["counts"]["wiggle_room"] < 106
    assert len(blocked["stats"]["meshes"]["obstacles"]) == 1


def test_volumetric_and_fibonacci_options(client):
    vol = client.post("/v1/reaching-field", json={**EXAMPLE, "checks": "volumetric"}).json()
    assert vol["stats"]["checks"] == "volumetric" and vol["stats"]["collision_tests"] > 0
    assert 0 < vol["stats"]["counts"]["wiggle_room"] < 106
    fib = client.post("/v1/reaching-field", json={**EXAMPLE, "grid": "fibonacci", "grid_size": 2000}).json()
    assert fib["stats"]["counts"]["grid"] == 2000


def test_left_hand(client):
    r = client.post("/v1/reaching-field", json={**EXAMPLE, "hand": "left"}).json()
    assert r["stats"]["hand"] == "left"


def test_aliases_serve_the_same_routes_and_stay_out_of_the_schema(client):
    assert client.post("/reaching-field", json=EXAMPLE).json()["samples"] == \
        client.post("/v1/reaching-field", json=EXAMPLE).json()["samples"]
    assert client.get("/models").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert "/v1/reaching-field" in paths and "/reaching-field" not in paths and "/models" not in paths


def test_checked_in_openapi_matches_the_app():
    served = create_app(Settings()).openapi()
    checked_in = json.loads((ROOT / "openapi/openapi.json").read_text())
    assert served == checked_in, "openapi/openapi.json is stale: run `grasp-service openapi --out openapi/openapi.json`"


def _with(mutator):
    body = copy.deepcopy(EXAMPLE)
    mutator(body)
    return body


def _b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode()


BAD_INPUTS = [
    ("non-finite vertex", set_field("object.mesh.vertices.3", [0.0, float("nan"), 0.0]), 422, "non_finite",
     "object.mesh.vertices[3]"),
    ("infinite receptacle vertex", set_field("receptacle.mesh.vertices.0", [float("inf"), 0.0, 0.0]), 422, "non_finite",
     "receptacle.mesh.vertices[0]"),
    ("face index out of range", set_field("object.mesh.faces.2", [0, 1, 100000]), 422, "face_index_out_of_range",
     "object.mesh.faces[2]"),
    ("negative face index", set_field("receptacle.mesh.faces.0", [0, -4, 1]), 422, "face_index_out_of_range",
     "receptacle.mesh.faces[0]"),
    ("no faces", set_field("object.mesh.faces", []), 422, "no_faces", "object.mesh.faces"),
    ("no vertices", set_field("object.mesh.vertices", []), 422, "no_vertices", "object.mesh.vertices"),
    ("degenerate mesh", set_field("object.mesh", {"vertices": [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]],
                                              "faces": [[0, 1, 2]]}), 422, "degenerate_mesh", "object.mesh"),
    ("object in millimetres", set_field("object.mesh", mesh_json(scenes.cup(40.0, 100.0))), 422, "implausible_scale",
     "object.mesh"),
    ("tiny receptacle", set_field("receptacle.mesh", mesh_json(trimesh.creation.box((1e-3,) * 3))), 422,
     "implausible_scale", "receptacle.mesh"),
    ("unknown format", set_field("object.mesh", {"data": "AAAA", "format": "fbx"}), 422, "invalid_request",
     "object.mesh.format"),
    ("invalid base64", set_field("object.mesh", {"data": "@@@@ not base64", "format": "ply"}), 422, "undecodable_mesh",
     "object.mesh.data"),
    ("undecodable data", set_field("object.mesh", {"data": _b64(b"\x00\x01garbage" * 10), "format": "glb"}), 422,
     "undecodable_mesh", "object.mesh.data"),
    ("point cloud, no faces", set_field("object.mesh", {"data": _b64(b"ply\nformat ascii 1.0\nelement vertex 3\n"
                                                                b"property float x\nproperty float y\n"
                                                                b"property float z\nend_header\n0 0 0\n"
                                                                b"0.1 0 0\n0 0.1 0\n"), "format": "ply"}),
     422, "no_faces", "object.mesh.data"),
    ("both mesh forms", set_field("object.mesh.data", "AAAA"), 422, "invalid_request", "object.mesh"),
    ("missing object", lambda b: b.pop("object"), 422, "invalid_request", "object"),
    ("unknown field", set_field("colour", "red"), 422, "invalid_request", "colour"),
    ("bad hand", set_field("hand", "both"), 422, "invalid_request", "hand"),
    ("zero samples", set_field("num_samples", 0), 422, "invalid_request", "num_samples"),
    ("too many samples", set_field("num_samples", 100000), 422, "too_many_samples", "num_samples"),
    ("negative seed", set_field("seed", -1), 422, "invalid_request", "seed"),
    ("betas too short", set_field("betas", [0.0] * 3), 422, "invalid_request", "betas"),
    ("body height of a giant", set_field("body_height_m", 3.5), 422, "invalid_request", "body_height_m"),
    ("not a rotation", set_field("object.pose.rotation", [[2, 0, 0], [0, 1, 0], [0, 0, 1]]), 422, "invalid_pose",
     "object.pose.rotation"),
    ("rotation wrong shape", set_field("object.pose.rotation", [[1, 0], [0, 1]]), 422, "invalid_request",
     "object.pose.rotation[0]"),
    ("ragged vertices", set_field("receptacle.mesh.vertices.1", [0.0, 1.0]), 422, "malformed_vertices",
     "receptacle.mesh.vertices"),
    ("ragged object faces", set_field("object.mesh.faces.1", [0, 1]), 422, "malformed_faces", "object.mesh.faces"),
    ("huge face index", set_field("object.mesh.faces.0", [0, 1, 2**70]), 422, "malformed_faces", "object.mesh.faces"),
    ("string vertex", set_field("receptacle.mesh.vertices.1", ["a", 1.0, 2.0]), 422, "invalid_request",
     "receptacle.mesh.vertices[1][0]"),
    ("closed box around the object", set_field("obstacles", [mesh_json(scenes.box((0.4, 0.4, 0.4), (0, -0.05, 0.95)))]),
     422, "unreachable", None),
]


@pytest.mark.parametrize(("name", "mutate", "status", "code", "field"), BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_gets_a_4xx_with_the_error_model(client, name, mutate, status, code, field):
    body = json.dumps(_with(mutate))  # json.dumps writes NaN/Infinity literals, as sloppy clients do
    r = client.post("/v1/reaching-field", content=body, headers={"content-type": "application/json"})
    err = error(r, status, code, field)
    if code == "unreachable":
        assert err["details"]["filter"] == "arm_direction"


def test_malformed_json_is_400(client):
    r = client.post("/v1/reaching-field", content=b'{"object": ', headers={"content-type": "application/json"})
    error(r, 400, "malformed_json")


def test_unknown_route_and_method(client):
    error(client.get("/v1/nothing-here"), 404, "not_found")
    error(client.get("/v1/reaching-field"), 405, "method_not_allowed")


def test_size_limits_answer_413():
    with make_client(max_mesh_vertices=100, max_mesh_faces=100, max_request_bytes=200_000) as c:
        big = _with(set_field("receptacle.mesh", mesh_json(scenes.subdivide_to(scenes.shelf_unit(), 400))))
        error(c.post("/v1/reaching-field", json=big), 413, "mesh_too_large", "receptacle.mesh.vertices")
        few_vertices_many_faces = _with(set_field("receptacle.mesh.faces", EXAMPLE["receptacle"]["mesh"]["faces"] * 2))
        error(c.post("/v1/reaching-field", json=few_vertices_many_faces), 413, "mesh_too_large",
              "receptacle.mesh.faces")
        big_shelf = mesh_json(scenes.subdivide_to(scenes.shelf_unit(), 8000))
        huge = json.dumps(_with(set_field("receptacle.mesh", big_shelf)))
        assert len(huge) > 200_000
        error(c.post("/v1/reaching-field", content=huge, headers={"content-type": "application/json"}), 413,
              "payload_too_large")

        def chunks():  # no Content-Length: the limit must still hold while streaming
            data = huge.encode()
            for i in range(0, len(data), 65536):
                yield data[i:i + 65536]

        r = c.post("/v1/reaching-field", content=chunks(), headers={"content-type": "application/json"})
        error(r, 413, "payload_too_large")
    with make_client(max_mesh_bytes=1000) as c:
        ply = trimesh.exchange.ply.export_ply(scenes.subdivide_to(scenes.shelf_unit(), 400))
        body = _with(set_field("receptacle.mesh", {"data": _b64(ply), "format": "ply"}))
        error(c.post("/v1/reaching-field", json=body), 413, "mesh_too_large", "receptacle.mesh.data")


def test_operations_doc_documents_every_setting():
    table = (ROOT / "docs" / "operations.md").read_text()
    for name in Settings.model_fields:
        assert f"| `GRASP_{name.upper()}` |" in table, f"docs/operations.md: no table row for GRASP_{name.upper()}"


def test_prometheus_metrics_count_requests_by_route():
    with make_client() as c:
        c.post("/v1/reaching-field", json=EXAMPLE)
        c.post("/v1/reaching-field", json=EXAMPLE)
        c.get("/v1/no-such-thing")
        text = c.get("/metrics").text
    assert 'grasp_http_requests_total{method="POST",route="/v1/reaching-field",status="200"} 2.0' in text
    assert 'route="unmatched",status="404"' in text
    assert 'grasp_http_request_duration_seconds_bucket{le="0.5",method="POST",route="/v1/reaching-field"}' in text
    assert 'grasp_mesh_cache{what="hits"} 1.0' in text
    assert 'grasp_jobs{status="queued"} 0.0' in text


def test_the_startup_heap_is_frozen_while_the_app_runs():
    """The collector's full passes skip what startup loaded (imports, models) and its young generation is collected
    less often while the app serves; shutdown restores both."""
    import gc

    from service.heap import YOUNG_THRESHOLD

    gc.unfreeze()  # (as another open app would leave them)
    gc.set_threshold(700, 10, 10)
    with make_client():
        assert gc.get_freeze_count() > 10_000
        assert gc.get_threshold() == (YOUNG_THRESHOLD, 10, 10)
    assert gc.get_freeze_count() == 0
    assert gc.get_threshold() == (700, 10, 10)
