"""Prometheus metrics: request counts and latencies per route, job counts by status, mesh-cache use.

One registry per app (so several apps in one process, as in tests, do not collide), served at ``GET /metrics``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

from fastapi import APIRouter, Depends, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.auth import metrics_access
from service.jobs.states import JobStatus

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class ServiceCollector:
    """Reads job counts and cache counters at scrape time, from the app's state."""

    def __init__(self, app) -> None:
        self.app = app

    def collect(self) -> Iterator[Metric]:
        jobs = GaugeMetricFamily("grasp_jobs", "Jobs by status", labels=["status"])
        backend = getattr(self.app.state, "jobs", None)
        if backend is not None:
            counts = backend.counts() if hasattr(backend, "counts") else {}
            for status in JobStatus:
                jobs.add_metric([str(status)], counts.get(str(status), 0))
        yield jobs
        if hasattr(backend, "live_workers"):
            yield GaugeMetricFamily("grasp_job_workers", "Worker processes seen in the last 10 s, on every machine",
                                    value=backend.live_workers())
        cache = GaugeMetricFamily("grasp_mesh_cache", "Obstacle-scene cache", labels=["what"])
        bundle = getattr(self.app.state, "bundle", None)
        if bundle is not None:
            c = bundle.scene_cache
            cache.add_metric(["hits"], c.hits)
            cache.add_metric(["misses"], c.misses)
            cache.add_metric(["entries"], len(c))
        yield cache


class Metrics:
    def __init__(self, app) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("grasp_http_requests", "HTTP requests", ["method", "route", "status"],
                                registry=self.registry)
        self.latency = Histogram("grasp_http_request_duration_seconds", "HTTP request handling time",
                                 ["method", "route"], buckets=LATENCY_BUCKETS, registry=self.registry)
        self.registry.register(ServiceCollector(app))


def route_label(scope: Scope) -> str:
    """The matched route's template (``/v1/jobs/{job_id}``), so labels stay few; ``unmatched`` otherwise.

    FastAPI hands over the route as declared in its router, without the ``/v1`` prefix it was included under;
    the prefix is read back from the request path (v1 routes are also served unprefixed, as aliases)."""
    template = getattr(scope.get("route"), "path", None)
    if template is None:
        return "unmatched"
    path = scope.get("path", "")
    if path.startswith("/v1/") and not template.startswith("/v1/"):
        return "/v1" + template
    return template


class MetricsMiddleware:
    """Times every HTTP request and labels it with its route template (``unmatched`` for unknown paths)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def sending(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, sending)
        finally:
            route = route_label(scope)
            method = scope.get("method", "")
            self.metrics.requests.labels(method, route, str(status)).inc()
            self.metrics.latency.labels(method, route).observe(time.perf_counter() - start)


router = APIRouter(tags=["health"])


@router.get("/metrics", summary="Prometheus metrics (a key unless `GRASP_METRICS_PUBLIC`)", response_class=Response,
            operation_id="metrics", dependencies=[Depends(metrics_access)],
            responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format"}})
def metrics(request: Request) -> Response:
    return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
