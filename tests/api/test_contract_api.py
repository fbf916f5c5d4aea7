"""The contract the OpenAPI document states, held by the service: strict types, the mesh's two forms, bounds,
``Allow`` on 405s, the shared error schema on every error response, links from submissions to the job resources,
``X-Request-ID`` on every response, one access line per request, and the body timeout for slow uploads."""

from __future__ import annotations

import asyncio
import copy
import json
import logging

import pytest

from service.api.app import create_app
from service.settings import Settings
from tests.helpers.clients import error
from tests.helpers.paths import ROOT

EXAMPLE = json.loads((ROOT / "openapi/examples/reaching_field_shelf.json").read_text())
REACH = json.loads((ROOT / "openapi/examples/reaching_body.json").read_text())
DOC = create_app(Settings()).openapi()


def _with(body: dict, **changes) -> dict:
    return {**copy.deepcopy(body), **changes}


@pytest.mark.parametrize(("field", "value"), [("correct", 0), ("correct", "true"), ("num_samples", True),
                                              ("num_samples", "2"), ("num_samples", 2.5), ("seed", False),
                                              ("seed", 2**53), ("hand", None)])
def test_schema_violations_are_refused(client, field, value):
    error(client.post("/v1/reaching-body", json=_with(REACH, **{field: value})), 422, "invalid_request", field)


def test_whole_floats_are_integers_as_json_schema_says(client):
    assert client.post("/v1/reaching-body", json=_with(REACH, num_samples=2.0, seed=7.0)).json()["seed"] == 7
    body = _with(EXAMPLE)
    body["object"]["mesh"]["faces"] = [[float(i) for i in f] for f in body["object"]["mesh"]["faces"]]
    a = client.post("/v1/reaching-field", json=body).json()
    assert a["samples"] == client.post("/v1/reaching-field", json=EXAMPLE).json()["samples"]
    body["object"]["mesh"]["faces"][0][0] = 0.5
    error(client.post("/v1/reaching-field", json=body), 422, "invalid_request")
    body["object"]["mesh"]["faces"][0][0] = True
    error(client.post("/v1/reaching-field", json=body), 422, "invalid_request")


@pytest.mark.parametrize("mesh", [{}, {"vertices": None, "faces": None, "data": "AAAA", "format": "ply"},
                                  {"data": "AAAA"}, {"vertices": [[0, 0, 0]], "faces": [[0, 0, 0]], "format": "ply"}])
def test_a_mesh_is_exactly_one_of_its_two_forms(client, mesh):
    body = _with(EXAMPLE)
    body["object"]["mesh"] = mesh
    error(client.post("/v1/reaching-field", json=body), 422, "invalid_request", "object.mesh")


def test_target_bounds_are_enforced_as_documented(client):
    for target, code in (([0.4, 0.1, 2.5], "out_of_reach"), ([0.4, 0.1, 0.01], "out_of_reach"),
                         ([3e89, 0.1, 1.0], "out_of_bounds")):
        error(client.post("/v1/reaching-body", json=_with(REACH, target=target)), 422, code, "target")
    prefix = DOC["components"]["schemas"]["ReachingBodyRequest"]["properties"]["target"]["prefixItems"]
    assert (prefix[2]["minimum"], prefix[2]["maximum"]) == (0.05, 2.0) and prefix[0]["maximum"] == 1e4


def test_a_405_names_every_method_of_the_resource(client):
    r = client.options("/v1/jobs/some-job")
    error(r, 405, "method_not_allowed")
    assert r.headers["allow"] == "DELETE, GET"
    assert client.put("/v1/jobs").headers["allow"] == "GET"
    assert client.get("/v1/wholebody").headers["allow"] == "POST"


def test_the_document_declares_keys_errors_limits_and_links():
    schemes = DOC["components"]["securitySchemes"]
    assert schemes["bearer"] == {"type": "http", "scheme": "bearer", "description": schemes["bearer"]["description"]}
    assert schemes["apiKeyHeader"]["in"] == "header" and schemes["apiKeyHeader"]["name"] == "X-API-Key"
    for path, item in DOC["paths"].items():
        for method, op in item.items():
            keyed = path.startswith("/v1/") or path == "/metrics"
            assert bool(op.get("security")) == keyed, (method, path)
            if keyed:
                assert "WWW-Authenticate" in op["responses"]["401"]["headers"], (method, path)
                assert "Retry-After" in op["responses"]["429"]["headers"], (method, path)
            if "requestBody" in op:
                assert {"400", "408", "413", "422"} <= set(op["responses"]), (method, path)
            for status, response in op["responses"].items():
                if status[0] in "45" and path != "/readyz":  # (its 503 is a state, not an error)
                    schema = response["content"]["application/json"]["schema"]
                    assert schema == {"$ref": "#/components/schemas/ErrorResponse"}, (method, path, status)
    assert "HTTPValidationError" not in DOC["components"]["schemas"]
    links = DOC["paths"]["/v1/wholebody"]["post"]["responses"]["202"]["links"]
    assert set(links) == {"getJob", "cancelJob", "jobEvents", "jobSceneGlb", "jobPreviewPng"}
    assert links["getJob"] == {"operationId": "getJob", "parameters": {"job_id": "$response.body#/job_id"},
                               "description": links["getJob"]["description"]}
    assert set(DOC["paths"]["/v1/grasp-jobs"]["post"]["responses"]["202"]["links"]) == {"getJob", "cancelJob",
                                                                                         "jobEvents"}
    schemas = DOC["components"]["schemas"]
    assert schemas["GraspRequest"]["properties"]["num_samples"]["maximum"] == 64
    assert schemas["GraspJobRequest"]["properties"]["num_samples"]["maximum"] == 1024
    assert schemas["WholeBodyRequest"]["properties"]["num_samples"]["maximum"] == 16
    assert [form["required"] for form in schemas["MeshIn"]["oneOf"]] == [["vertices", "faces"], ["data", "format"]]
    assert all(form["additionalProperties"] is False for form in schemas["MeshIn"]["oneOf"])
    assert schemas["ReachingBodyRequest"]["properties"]["correct"]["type"] == "boolean"
    example = DOC["paths"]["/v1/wholebody"]["post"]["requestBody"]["content"]["application/json"]["examples"]
    assert example["wholebody_small"]["value"]["optimization"]["max_iterations"] == 30


def test_the_document_follows_the_deployment():
    doc = create_app(Settings(max_sync_samples=8, max_mesh_vertices=500, metrics_public=True)).openapi()
    assert doc["components"]["schemas"]["GraspRequest"]["properties"]["num_samples"]["maximum"] == 8
    assert doc["components"]["schemas"]["MeshIn"]["oneOf"][0]["properties"]["vertices"]["maxItems"] == 500
    assert "security" not in doc["paths"]["/metrics"]["get"]


def test_every_response_has_a_request_id(client):
    r = client.get("/healthz")
    assert len(r.headers["x-request-id"]) == 32
    assert client.get("/healthz", headers={"X-Request-ID": "trace-42.a"}).headers["x-request-id"] == "trace-42.a"
    forged = client.get("/healthz", headers={"X-Request-ID": "bad id\tx"}).headers["x-request-id"]
    assert forged != "bad id\tx" and len(forged) == 32  # unusable ids (spaces, controls, > 128) are replaced
    for r in (client.get("/v1/nowhere"), client.options("/v1/jobs/x"), client.post("/v1/grasp", json={})):
        assert r.status_code >= 400 and len(r.headers["x-request-id"]) == 32


def test_one_structured_access_line_per_request(client, caplog):
    with caplog.at_level(logging.INFO, logger="service.access"):
        client.get("/v1/jobs/abc", headers={"X-Request-ID": "req-1"})
        client.post("/v1/reaching-field", json=EXAMPLE)
    lines = [json.loads(r.getMessage()) for r in caplog.records if r.name == "service.access"]
    assert len(lines) == 2
    first, second = lines
    assert set(first) == {"method", "route", "status", "ms", "key", "request_id"}
    assert (first["method"], first["route"], first["status"], first["key"], first["request_id"]) == \
        ("GET", "/v1/jobs/{job_id}", 404, None, "req-1")
    assert second["route"] == "/v1/reaching-field" and second["status"] == 200 and second["ms"] > 0


def test_a_body_that_stops_arriving_is_cut_off_with_408():
    """Called as ASGI with a client that sends part of a body and then nothing (no server, no models needed)."""
    app = create_app(Settings(body_timeout_s=0.2))
    sent: list[dict] = []

    async def run() -> None:
        chunks = [{"type": "http.request", "body": b'{"object": ', "more_body": True}]

        async def receive() -> dict:
            if chunks:
                return chunks.pop()
            await asyncio.sleep(30)  # a stalled client
            return {"type": "http.disconnect"}

        async def send(message: dict) -> None:
            sent.append(message)

        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                 "scheme": "http", "path": "/v1/reaching-field", "raw_path": b"/v1/reaching-field",
                 "query_string": b"", "headers": [(b"content-type", b"application/json"),
                                                   (b"content-length", b"5000")],
                 "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80), "root_path": "", "state": {}}
        await asyncio.wait_for(app(scope, receive, send), timeout=10)

    asyncio.run(run())
    start = sent[0]
    assert start["status"] == 408
    assert (b"connection", b"close") in start["headers"]
    assert json.loads(sent[1]["body"])["error"]["code"] == "request_timeout"
