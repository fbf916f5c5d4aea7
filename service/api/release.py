"""Memory back after large requests: once a request whose body was large has been answered, the API process hands
the pages its parsing freed back to the system (:func:`service.memory.release`, in a thread), so that its resident
size does not keep the high-water mark of the largest meshes it was sent."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.memory import release

LARGE_BODY_BYTES = 256 * 1024  # a few thousand faces of JSON mesh


class ReleaseAfterLargeRequests:
    """ASGI middleware: after a request of more than ``min_bytes`` of body has been answered, ``then`` (by default
    :func:`release`) in a thread."""

    def __init__(self, app: ASGIApp, min_bytes: int = LARGE_BODY_BYTES,
                 then: Callable[[], None] = release) -> None:
        self.app = app
        self.min_bytes = min_bytes
        self.then = then

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        seen = 0

        async def counting_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
            return message

        try:
            await self.app(scope, counting_receive, send)
        finally:
            if seen > self.min_bytes:
                await asyncio.to_thread(self.then)
