"""Memory back after large requests: once a request whose body or answer was large (a mesh sent, a job's result
fetched) has been answered, the API process hands the pages their parsing and encoding freed back to the system
(:func:`service.memory.release`, in a thread), so that its resident size does not keep the high-water mark of the
largest meshes and results it handled."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.memory import release

LARGE_BODY_BYTES = 256 * 1024  # a few thousand faces of JSON mesh; a whole-body result is several times more


class ReleaseAfterLargeRequests:
    """ASGI middleware: after a request whose body or answer held more than ``min_bytes`` has been answered,
    ``then`` (by default :func:`release`) in a thread."""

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

        async def counting_send(message: Message) -> None:
            nonlocal seen
            if message["type"] == "http.response.body":
                seen += len(message.get("body", b""))
            await send(message)

        try:
            await self.app(scope, counting_receive, counting_send)
        finally:
            if seen > self.min_bytes:
                await asyncio.to_thread(self.then)
