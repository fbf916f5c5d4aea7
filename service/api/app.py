"""The app factory: one FastAPI app per call, with settings and a ModelBundle injected."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import APIRouter, Depends, FastAPI

from service import __version__
from service.api import metrics
from service.api.auth import ApiKeys
from service.api.contract import install_document
from service.api.errors import RouteMethods, install_error_handlers
from service.api.limits import BodySizeLimit, BodyTimeout
from service.api.metrics import Metrics, MetricsMiddleware
from service.api.quotas import RateLimiter, rate_limiter, within_rate
from service.api.release import ReleaseAfterLargeRequests
from service.api.request_context import RequestContext
from service.api.routers import grasp, health, jobs, reaching_body, reaching_field, samples, viewer, wholebody
from service.heap import freeze_startup_heap, thaw
from service.jobs.backend import JobBackend
from service.jobs.embedded import EmbeddedBackend
from service.runtime import ModelBundle, bundle_loader_for, load_bundle
from service.settings import Settings
from service.usecases.jobs import JOB_KINDS

V1_ROUTERS: list[APIRouter] = [health.models_router, reaching_field.router, grasp.router, reaching_body.router,
                               jobs.router, wholebody.router, samples.router]


def embedded_backend(settings: Settings, handler_specs: dict[str, str] | None = None) -> EmbeddedBackend:
    """The embedded job backend configured from settings (job kinds default to the service's own)."""
    return EmbeddedBackend(
        settings.data_dir, JOB_KINDS if handler_specs is None else handler_specs,
        bundle_factory=bundle_loader_for(settings, wholebody=handler_specs is None),
        workers=settings.workers, queue_limit=settings.queue_limit, max_attempts=settings.job_max_attempts,
        result_ttl_s=settings.result_ttl_s, heartbeat_timeout_s=settings.job_heartbeat_timeout_s,
        owner_limit=settings.max_jobs_per_key or None,
    )


def job_backend(settings: Settings, handler_specs: dict[str, str] | None = None) -> JobBackend:
    """The job backend the settings choose (``GRASP_QUEUE``): embedded, or Celery on Redis (whose workers run
    as `grasp-service worker`, so the API only needs the job kinds' names)."""
    if settings.queue == "celery":
        from service.jobs.celery_backend import CeleryBackend  # (celery and kombu only where the queue is theirs)

        return CeleryBackend(
            settings.redis_url, JOB_KINDS if handler_specs is None else handler_specs,
            queue_limit=settings.queue_limit, max_attempts=settings.job_max_attempts,
            result_ttl_s=settings.result_ttl_s, heartbeat_timeout_s=settings.job_heartbeat_timeout_s,
            visibility_timeout_s=settings.job_visibility_timeout_s, owner_limit=settings.max_jobs_per_key or None)
    return embedded_backend(settings, handler_specs)


DESCRIPTION = """On-demand 3D whole-body grasp synthesis (CWGrasp, 3DV 2025).

Conventions: world frame z-up, metres, floor at z = 0. The `/v1/` paths are the stable contract; every route is
also served at its unversioned path (`/reaching-field`, ...) as an alias of the current version.

When the deployment has API keys, every `/v1` route needs one (`Authorization: Bearer <key>` or `X-API-Key`; use
**Authorize** on this page to paste it): jobs belong to the key that submitted them, and each key has a request rate
and a cap on its queued and running jobs. `/healthz` and `/readyz` are open.
"""


def create_app(settings: Settings | None = None, bundle: ModelBundle | None = None,
               jobs_backend: JobBackend | None = None, limiter: RateLimiter | None = None) -> FastAPI:
    """Build the app; models load and the job backend starts at startup unless given ready (tests, workers).
    ``limiter`` replaces the settings' per-key rate limiter (tests inject one with their own clock)."""
    settings = settings or Settings()
    api_keys = ApiKeys.from_settings(settings)  # a malformed key list stops the service here

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if app.state.bundle is None:
            app.state.bundle = load_bundle(settings)
        if app.state.jobs is None:
            app.state.jobs = job_backend(settings)
        app.state.jobs.start()
        thresholds = freeze_startup_heap()  # (service.heap: the collector's cost per large request)
        try:
            yield
        finally:
            app.state.jobs.stop()
            thaw(thresholds)

    app = FastAPI(title="Whole-body grasp service", version=__version__, description=DESCRIPTION,
                  lifespan=lifespan, docs_url=None, redoc_url=None)  # /docs, /redoc: routers.viewer, no CDN
    app.state.settings = settings
    app.state.bundle = bundle
    app.state.jobs = jobs_backend
    app.state.api_keys = api_keys
    app.state.rate_limiter = limiter if limiter is not None else rate_limiter(settings)
    app.state.metrics = Metrics(app)
    install_error_handlers(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_request_bytes)
    app.add_middleware(BodyTimeout, timeout_s=settings.body_timeout_s)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    app.add_middleware(RequestContext)
    app.add_middleware(ReleaseAfterLargeRequests)
    app.state.route_methods = RouteMethods()
    for router in (health.router, metrics.router, viewer.router):  # open without a key
        app.include_router(router)
        app.state.route_methods.add(router)
    viewer.mount_static(app)
    keyed = [Depends(within_rate)]  # the caller's key, then one request from its budget
    for router in V1_ROUTERS:
        app.include_router(router, prefix="/v1", dependencies=keyed)
        app.include_router(router, include_in_schema=False, dependencies=keyed)
        app.state.route_methods.add(router, "/v1")
        app.state.route_methods.add(router)
    install_document(app, settings)
    return app
