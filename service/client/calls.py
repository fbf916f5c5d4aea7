"""Every endpoint of the API as a request description (method, path, query, body, how to read the answer), so the
sync and the async client send the same requests; and the reader of the job event stream."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import httpx

from service.client.errors import GraspServiceError
from service.client.meshes import MeshLike, mesh_in
from service.schemas.grasp import GraspResponse
from service.schemas.jobs import JobAccepted, JobList, JobOut, ProgressOut
from service.schemas.reaching_body import ReachingBodyResponse
from service.schemas.reaching_field import ReachingFieldResponse
from service.schemas.samples import SampleList
from service.schemas.wholebody import WholeBodyJobOut

FINAL = ("succeeded", "failed", "cancelled")


@dataclass
class Call:
    method: str
    path: str
    parse: Callable[[httpx.Response], Any]
    params: dict[str, Any] = field(default_factory=dict)
    json: Any = None
    headers: dict[str, str] = field(default_factory=dict)


@dataclass
class JobEvent:
    """One server-sent event of a job: ``progress`` (on every change) or the final ``status``."""

    event: str
    job_id: str
    status: str
    progress: ProgressOut | None
    data: dict


def check(r: httpx.Response) -> httpx.Response:
    """The response, or :class:`GraspServiceError` with the error envelope's code, message and details."""
    if r.is_success:
        return r
    try:
        err = r.json()["error"]
        code, message, details = err["code"], err["message"], err.get("details")
    except (ValueError, KeyError, TypeError):
        code, message, details = "http_error", r.text[:500] or r.reason_phrase, None
    raise GraspServiceError(r.status_code, code, message, details, dict(r.headers))


def _json(r: httpx.Response) -> Any:
    return r.json()


def _bytes(r: httpx.Response) -> bytes:
    return r.content


def _model(model: type) -> Callable[[httpx.Response], Any]:
    return lambda r: model.model_validate(r.json())


def _job(r: httpx.Response) -> JobOut:
    data = r.json()
    return (WholeBodyJobOut if data.get("kind") == "wholebody" and data.get("result") else JobOut).model_validate(data)


def _submitted(r: httpx.Response) -> JobAccepted | JobOut:
    return _job(r) if r.status_code == 200 else JobAccepted.model_validate(r.json())


def _body(**fields: Any) -> dict:
    return {k: v for k, v in fields.items() if v is not None}


def _scene(mesh: MeshLike | None, pose: dict | None = None) -> dict | None:
    if mesh is None:
        return None
    return _body(mesh=mesh_in(mesh), pose=pose)


def healthz() -> Call:
    return Call("GET", "/healthz", _json)


def readyz() -> Call:
    return Call("GET", "/readyz", _json)


def models() -> Call:
    return Call("GET", "/v1/models", _json)


def metrics() -> Call:
    return Call("GET", "/metrics", lambda r: r.text)


def openapi() -> Call:
    return Call("GET", "/openapi.json", _json)


def reaching_field(obj: MeshLike, receptacle: MeshLike | None, *, hand: str, num_samples: int, seed: int | None,
                   object_pose: dict | None, obstacles: Sequence[MeshLike], extra: dict) -> Call:
    body = _body(object=_scene(obj, object_pose), receptacle=_scene(receptacle), hand=hand, num_samples=num_samples,
                 seed=seed, obstacles=[mesh_in(m) for m in obstacles] or None, **extra)
    return Call("POST", "/v1/reaching-field", _model(ReachingFieldResponse), json=body)


def grasp(obj: MeshLike, *, receptacle: MeshLike | None, hand: str, approach_direction: Sequence[float] | None,
          num_samples: int, seed: int | None, object_pose: dict | None, extra: dict) -> Call:
    body = _body(object=_scene(obj, object_pose), receptacle=_scene(receptacle), hand=hand,
                 approach_direction=list(approach_direction) if approach_direction is not None else None,
                 num_samples=num_samples, seed=seed, **extra)
    return Call("POST", "/v1/grasp", _model(GraspResponse), json=body)


def reaching_body(target: Sequence[float], approach_direction: Sequence[float], *, hand: str, num_samples: int,
                  seed: int | None, extra: dict) -> Call:
    body = _body(target=list(target), approach_direction=list(approach_direction), hand=hand,
                 num_samples=num_samples, seed=seed, **extra)
    return Call("POST", "/v1/reaching-body", _model(ReachingBodyResponse), json=body)


def submit_wholebody(obj: MeshLike, receptacle: MeshLike, *, hand: str, num_samples: int, seed: int | None,
                     profile: str, max_iterations: int | None, object_pose: dict | None,
                     obstacles: Sequence[MeshLike], wait_s: float, idempotency_key: str | None,
                     extra: dict) -> Call:
    body = _body(object=_scene(obj, object_pose), receptacle=_scene(receptacle), hand=hand, num_samples=num_samples,
                 seed=seed, optimization=_body(profile=profile, max_iterations=max_iterations),
                 obstacles=[mesh_in(m) for m in obstacles] or None, wait_s=wait_s or None, **extra)
    return submit_request(body, idempotency_key)


def submit_request(body: dict, idempotency_key: str | None = None) -> Call:
    """``POST /v1/wholebody`` with a ready request body (e.g. :func:`sample`'s)."""
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    return Call("POST", "/v1/wholebody", _submitted, json=body, headers=headers)


def job(job_id: str) -> Call:
    return Call("GET", f"/v1/jobs/{job_id}", _job)


def jobs(status: str | None, limit: int) -> Call:
    return Call("GET", "/v1/jobs", _model(JobList), params=_body(status=status, limit=limit))


def cancel(job_id: str) -> Call:
    return Call("DELETE", f"/v1/jobs/{job_id}", _job)


def scene_glb(job_id: str, sample: int, rigged: bool, influences: int) -> Call:
    params = {"sample": sample, **({"rigged": "true", "influences": influences} if rigged else {})}
    return Call("GET", f"/v1/jobs/{job_id}/scene.glb", _bytes, params=params)


def avatar_glb(job_id: str, sample: int, influences: int) -> Call:
    return Call("GET", f"/v1/jobs/{job_id}/avatar.glb", _bytes, params={"sample": sample, "influences": influences})


def preview_png(job_id: str, sample: int, size: int) -> Call:
    return Call("GET", f"/v1/jobs/{job_id}/preview.png", _bytes, params={"sample": sample, "size": size})


def samples() -> Call:
    return Call("GET", "/v1/samples", _model(SampleList))


def sample(name: str) -> Call:
    return Call("GET", f"/v1/samples/{name}", _json)


def events_path(job_id: str) -> str:
    return f"/v1/jobs/{job_id}/events"


class EventReader:
    """Server-sent events line by line → :class:`JobEvent` (pings and comments skipped)."""

    def __init__(self) -> None:
        self.name, self.data = "message", []

    def feed(self, line: str) -> JobEvent | None:
        line = line.rstrip("\r")
        if line.startswith("event:"):
            self.name = line[6:].strip()
        elif line.startswith("data:"):
            self.data.append(line[5:].lstrip())
        elif not line and self.data:
            data = json.loads("\n".join(self.data))
            event = JobEvent(self.name, data.get("job_id", ""), data.get("status", ""),
                             ProgressOut.model_validate(data["progress"]) if data.get("progress") else None, data)
            self.name, self.data = "message", []
            return event
        elif not line:
            self.name = "message"
        return None
