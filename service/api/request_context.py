"""Request hygiene as pure ASGI middleware: an ``X-Request-ID`` on every response (the client's when it sent a
usable one), the headers dependencies left in ``request.state.response_headers`` (``RateLimit-*``), and one JSON log
line per request: method, route, status, milliseconds, key name, request id. Keys themselves are never logged."""

from __future__ import annotations

import json
import logging
import re
import sys
import time
import uuid

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.metrics import route_label

REQUEST_ID = "X-Request-ID"
USABLE_ID = re.compile(r"^[A-Za-z0-9._:/+=-]{1,128}$")  # anything else is replaced (no log injection)
access_log = logging.getLogger("service.access")


def configure_access_log(level: str) -> None:
    """Access lines go to standard error as bare JSON, one per line, at INFO."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    access_log.handlers[:] = [handler]
    access_log.setLevel(level.upper())
    access_log.propagate = False


def request_id(scope: Scope) -> str:
    """The client's ``X-Request-ID`` when usable, else a fresh one."""
    for name, value in scope.get("headers", ()):
        if name == b"x-request-id":
            text = value.decode("latin-1")
            if USABLE_ID.match(text):
                return text
    return uuid.uuid4().hex


class RequestContext:
    """Outermost middleware: request id in, request id and extra headers out, an access line when done."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = request_id(scope)
        state = scope.setdefault("state", {})
        state["request_id"] = rid
        start = time.perf_counter()
        status = 500

        async def sending(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                headers = [(k, v) for k, v in message.get("headers", ()) if k.lower() != b"x-request-id"]
                headers.append((b"x-request-id", rid.encode()))
                present = {k.lower() for k, _ in headers}
                for k, v in state.get("response_headers", {}).items():
                    if k.lower().encode() not in present:
                        headers.append((k.lower().encode(), v.encode()))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, sending)
        finally:
            if access_log.isEnabledFor(logging.INFO):
                access_log.info(json.dumps({
                    "method": scope.get("method", ""), "route": route_label(scope), "status": status,
                    "ms": round((time.perf_counter() - start) * 1000.0, 2), "key": state.get("key_name"),
                    "request_id": rid}))
