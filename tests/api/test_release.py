"""The API hands memory back after large requests (service/api/release.py): once a request with a large body or a
large answer has been answered, never before, and not after small ones; the app installs it."""

from __future__ import annotations

import threading

from starlette.applications import Starlette
from starlette.responses import PlainTextResponse
from starlette.routing import Route
from starlette.testclient import TestClient

from service.api.release import ReleaseAfterLargeRequests


def test_memory_goes_back_after_a_large_request_is_answered_and_not_after_small_ones():
    events: list[str] = []
    released = threading.Event()

    async def echo(request):
        body = await request.body()
        events.append(f"answered {len(body)}")
        return PlainTextResponse(str(len(body)))

    async def result(request):
        events.append("result")
        return PlainTextResponse("y" * 5000)

    def then():
        events.append("released")
        released.set()

    app = ReleaseAfterLargeRequests(Starlette(routes=[Route("/", echo, methods=["POST"]),
                                                                Route("/result", result)]), min_bytes=1000,
                                    then=then)
    with TestClient(app) as client:
        assert client.post("/", content=b"x" * 10).text == "10"
        assert events == ["answered 10"]
        assert client.post("/", content=b"x" * 5000).text == "5000"
        assert released.wait(5)
        released.clear()
        assert len(client.get("/result").text) == 5000
        assert released.wait(5)
    assert events == ["answered 10", "answered 5000", "released", "result", "released"]


def test_the_app_releases_after_large_requests():
    from service.api.app import create_app

    app = create_app()
    assert any(m.cls is ReleaseAfterLargeRequests for m in app.user_middleware)
