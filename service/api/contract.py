"""The OpenAPI document says everything the service enforces: what FastAPI derives from the routes and schemas,
completed here with what it cannot see — the shared error schema on every error response (FastAPI's own 422 model
is not what the service answers), 401 and ``rate_limited`` 429 on every keyed route, the body errors of every route
with a body, this deployment's limits (sample counts, mesh sizes), and links from each job submission to the job's
resources, so that a generated client (or a fuzzer) can follow a job from its submission."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service.core.paths import REPO_ROOT
from service.settings import Settings

EXAMPLES_DIR = REPO_ROOT / "openapi" / "examples"
# operationId -> the bundled request shown as its example (and sent first by the contract fuzzing)
EXAMPLES = {"reachingField": "reaching_field_shelf.json", "grasp": "grasp_cup.json", "submitGraspJob": "grasp_cup.json",
            "reachingBody": "reaching_body.json", "submitReachingBodyJob": "reaching_body.json",
            "submitWholebody": "wholebody_small.json"}

ERROR_REF = {"$ref": "#/components/schemas/ErrorResponse"}
INTEGER_HEADER = {"schema": {"type": "integer"}, "required": True}
RATE_HEADERS = {
    "Retry-After": {"description": "Seconds until the key may call again", **INTEGER_HEADER},
    "RateLimit-Limit": {"description": "Requests per minute this key may make", **INTEGER_HEADER},
    "RateLimit-Remaining": {"description": "Requests left in the key's budget now", **INTEGER_HEADER},
    "RateLimit-Reset": {"description": "Seconds until the budget is full again", **INTEGER_HEADER},
}
BODY_ERRORS = {
    "400": "Malformed JSON (`malformed_json`)",
    "408": "The body did not arrive within `GRASP_BODY_TIMEOUT_S` (`request_timeout`)",
    "413": "Request body or a mesh over the configured limits (`payload_too_large`, `mesh_too_large`)",
    "422": "Invalid input: the schema (`invalid_request`) or what it cannot say (a named code, docs/api.md)",
}
# (component, property) -> the setting that bounds it in this deployment
SAMPLE_LIMITS = {
    "GraspRequest": "max_sync_samples", "GraspJobRequest": "max_samples",
    "ReachingBodyRequest": "max_sync_samples", "ReachingBodyJobRequest": "max_samples",
    "ReachingFieldRequest": "max_samples", "WholeBodyRequest": "max_wholebody_samples",
}
JOB_LINKS = {
    "getJob": "The job, with its result once it has succeeded",
    "cancelJob": "Cancel the job",
    "jobEvents": "The job's progress as server-sent events",
}
SCENE_LINKS = {
    "jobSceneGlb": "A succeeded job's sample as a binary glTF scene",
    "jobPreviewPng": "A succeeded job's sample rendered as a PNG",
}
SUBMISSIONS = {"submitWholebody": {**JOB_LINKS, **SCENE_LINKS}, "submitGraspJob": JOB_LINKS,
               "submitReachingBodyJob": JOB_LINKS}


def _error(description: str, headers: dict | None = None) -> dict:
    out: dict[str, Any] = {"description": description, "content": {"application/json": {"schema": ERROR_REF}}}
    if headers:
        out["headers"] = headers
    return out


def _links(operations: dict[str, str], job_id: str) -> dict:
    return {op: {"operationId": op, "parameters": {"job_id": job_id}, "description": text}
            for op, text in operations.items()}


def _complete_operation(op: dict, *, public: bool) -> None:
    responses = op.setdefault("responses", {})
    for status, response in responses.items():
        if status.startswith(("4", "5")) and "content" in response:
            for media in response["content"].values():
                if media.get("schema", {}).get("$ref", "").endswith("/HTTPValidationError"):
                    media["schema"] = ERROR_REF
    if "requestBody" in op:
        for status, text in BODY_ERRORS.items():
            responses.setdefault(status, _error(text))
    if op.get("security") and not public:
        responses.setdefault("401", _error("No API key, or an unknown one (`unauthenticated`); see "
                                           "`WWW-Authenticate`", {"WWW-Authenticate": {
                                               "description": "`Bearer realm=\"grasp-service\"`",
                                               "schema": {"type": "string"}, "required": True}}))
        if "429" in responses:
            responses["429"].setdefault("headers", {}).setdefault("Retry-After", RATE_HEADERS["Retry-After"])
        else:
            responses["429"] = _error("This key is over its request rate (`rate_limited`)", RATE_HEADERS)
    if public:
        op.pop("security", None)


def _add_example(op: dict) -> None:
    name = EXAMPLES.get(op.get("operationId", ""))
    path = EXAMPLES_DIR / name if name else None
    if path is None or not path.is_file():  # (an install without the repository's openapi/ folder)
        return
    media = op["requestBody"]["content"]["application/json"]
    media["examples"] = {path.stem: {"summary": f"openapi/examples/{name}", "value": json.loads(path.read_text())}}


def _apply_limits(schemas: dict, settings: Settings) -> None:
    for name, setting in SAMPLE_LIMITS.items():
        if name in schemas:
            schemas[name]["properties"]["num_samples"]["maximum"] = getattr(settings, setting)
    mesh = schemas.get("MeshIn")
    if mesh is not None:
        inline, encoded = mesh["oneOf"]
        inline["properties"]["vertices"]["maxItems"] = settings.max_mesh_vertices
        inline["properties"]["faces"]["maxItems"] = settings.max_mesh_faces
        encoded["properties"]["data"]["maxLength"] = 4 * math.ceil(settings.max_mesh_bytes / 3)


def build_document(app: FastAPI, settings: Settings) -> dict:
    """The app's OpenAPI document for this deployment's settings."""
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    doc = copy.deepcopy(doc)
    for path, item in doc.get("paths", {}).items():
        for op in item.values():
            public = path == "/metrics" and settings.metrics_public
            _complete_operation(op, public=public)
            _add_example(op)
            links = SUBMISSIONS.get(op.get("operationId", ""))
            if links:
                for status in ("200", "202"):
                    if status in op["responses"]:
                        op["responses"][status]["links"] = _links(links, "$response.body#/job_id")
    schemas = doc.get("components", {}).get("schemas", {})
    for unused in ("HTTPValidationError", "ValidationError"):
        schemas.pop(unused, None)
    _apply_limits(schemas, settings)
    return doc


def install_document(app: FastAPI, settings: Settings) -> None:
    """Serve :func:`build_document` at ``/openapi.json`` (built once, on first use)."""

    def openapi() -> dict:
        if app.openapi_schema is None:
            app.openapi_schema = build_document(app, settings)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
