"""The error model: every failure is ``{"error": {"code", "message", "details"}}`` with a fitting status."""

from __future__ import annotations

import logging

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path

from service.api.auth import REALM, Unauthenticated
from service.api.quotas import RateLimited
from service.core.errors import CoreError, MeshTooLarge, ModelUnavailable, Unreachable
from service.jobs.backend import (
    IdempotencyConflict,
    JobError,
    JobFinished,
    JobNotFound,
    QueueFull,
    QueueUnavailable,
    QuotaExceeded,
)

log = logging.getLogger("service.api")

HTTP_CODES = {
    400: "bad_request",  # (a body FastAPI cannot read at all; unparsable JSON is `malformed_json`)
    404: "not_found",
    401: "unauthenticated",
    405: "method_not_allowed",
    408: "request_timeout",
    409: "conflict",
    413: "payload_too_large",
    415: "unsupported_media_type",
    422: "invalid_request",
    429: "too_many_requests",
    503: "unavailable",
}


def error_response(status: int, code: str, message: str, details: object = None,
                   headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(status_code=status, content={"error": {"code": code, "message": message,
                                                               "details": details}}, headers=headers)


def field_path(loc: tuple) -> str:
    """``("body", "object", "mesh", "vertices", 3)`` → ``"object.mesh.vertices[3]"``."""
    out = ""
    for part in loc[1:] if loc and loc[0] == "body" else loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "body"


async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = exc.errors()
    if any(e.get("type") == "json_invalid" for e in errors):
        return error_response(400, "malformed_json", "request body is not valid JSON",
                              [{"message": e.get("msg"), "position": e.get("ctx", {}).get("error")}
                               for e in errors])
    details = [{"field": field_path(tuple(e.get("loc", ()))), "message": e.get("msg"), "type": e.get("type")}
               for e in errors]
    first = details[0] if details else {"field": "body", "message": "invalid"}
    return error_response(422, "invalid_request", f"{first['field']}: {first['message']}", details)


async def _core(request: Request, exc: CoreError) -> JSONResponse:
    status = 413 if isinstance(exc, MeshTooLarge) else 503 if isinstance(exc, ModelUnavailable) else 422
    return error_response(status, exc.code, exc.message, exc.details or None)


class RouteMethods:
    """The methods served at each path template, for the ``Allow`` header of a 405: Starlette's own names only the
    methods of the first route that matched the path (``GET`` for ``/v1/jobs/{job_id}``, not its ``DELETE``)."""

    def __init__(self) -> None:
        self.entries: list[tuple[object, set[str]]] = []

    def add(self, router: APIRouter, prefix: str = "") -> None:
        for route in router.routes:
            methods = getattr(route, "methods", None)
            if methods:
                regex, _, _ = compile_path(prefix + route.path)
                self.entries.append((regex, set(methods)))

    def allowed(self, path: str) -> list[str]:
        return sorted(set().union(*(methods for regex, methods in self.entries if regex.match(path))))


async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = HTTP_CODES.get(exc.status_code, "error")
    message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
    headers = dict(getattr(exc, "headers", None) or {})
    methods = getattr(request.app.state, "route_methods", None)
    if exc.status_code == 405 and methods is not None:
        headers["Allow"] = ", ".join(methods.allowed(request.url.path))
    return error_response(exc.status_code, code, message, headers=headers or None)


async def _unauthenticated(request: Request, exc: Unauthenticated) -> JSONResponse:
    challenge = f'Bearer realm="{REALM}"'
    if exc.invalid:
        challenge += ', error="invalid_token"'
    return error_response(401, "unauthenticated", exc.message, headers={"WWW-Authenticate": challenge})


async def _rate_limited(request: Request, exc: RateLimited) -> JSONResponse:
    d = exc.decision
    return error_response(429, "rate_limited", str(exc), {"limit_per_min": d.limit, "retry_after_s": d.retry_after_s},
                          headers=d.headers())


async def _job(request: Request, exc: JobError) -> JSONResponse:
    if isinstance(exc, JobNotFound):
        return error_response(404, "job_not_found", f"no job {exc} (unknown, or its retention expired)")
    if isinstance(exc, JobFinished):
        return error_response(409, "job_finished", f"job {exc} already finished; it cannot be cancelled")
    if isinstance(exc, IdempotencyConflict):
        return error_response(409, "idempotency_conflict",
                              "this Idempotency-Key was used with a different request", {"key": str(exc)})
    if isinstance(exc, QuotaExceeded):
        return error_response(429, "quota_exceeded", f"{exc}; wait for one to finish, or cancel one",
                              {"active": exc.active, "limit": exc.limit, "retry_after_s": exc.retry_after_s},
                              headers={"Retry-After": str(exc.retry_after_s)})
    if isinstance(exc, QueueFull):
        return error_response(429, "queue_full", f"{exc}; retry later",
                              {"depth": exc.depth, "limit": exc.limit, "retry_after_s": exc.retry_after_s},
                              headers={"Retry-After": str(exc.retry_after_s)})
    if isinstance(exc, QueueUnavailable):
        return error_response(503, "queue_unavailable", "the job queue cannot be reached; retry later",
                              {"retry_after_s": exc.retry_after_s}, headers={"Retry-After": str(exc.retry_after_s)})
    return error_response(503, "unavailable", str(exc))


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return error_response(500, "internal_error", "internal server error")


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, _validation)
    app.add_exception_handler(Unreachable, _core)
    app.add_exception_handler(CoreError, _core)
    app.add_exception_handler(JobError, _job)
    app.add_exception_handler(Unauthenticated, _unauthenticated)
    app.add_exception_handler(RateLimited, _rate_limited)
    app.add_exception_handler(StarletteHTTPException, _http)
    app.add_exception_handler(Exception, _unexpected)
