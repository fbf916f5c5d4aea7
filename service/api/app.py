"""The app factory: one FastAPI app per call, with settings and a ModelBundle injected."""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import APIRouter, FastAPI

from service import __version__
from service.api.errors import install_error_handlers
from service.api.limits import BodySizeLimit
from service.api.routers import health, reaching_field
from service.core.bundle import ModelBundle
from service.settings import Settings

V1_ROUTERS: list[APIRouter] = [health.models_router, reaching_field.router]

DESCRIPTION = """On-demand 3D whole-body grasp synthesis (CWGrasp, 3DV 2025).

Conventions: world frame z-up, metres, floor at z = 0. The `/v1/` paths are the stable contract; every route is
also served at its unversioned path (`/reaching-field`, ...) as an alias of the current version.
"""


def create_app(settings: Settings | None = None, bundle: ModelBundle | None = None) -> FastAPI:
    """Build the app; models load at startup unless a ready ``bundle`` is given (tests, workers)."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if app.state.bundle is None:
            app.state.bundle = ModelBundle.load(device=settings.device, model_dir=settings.model_dir,
                                                cache_size=settings.mesh_cache_size)
        yield

    app = FastAPI(title="Whole-body grasp service", version=__version__, description=DESCRIPTION,
                  lifespan=lifespan)
    app.state.settings = settings
    app.state.bundle = bundle
    install_error_handlers(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_request_bytes)
    app.include_router(health.router)
    for router in V1_ROUTERS:
        app.include_router(router, prefix="/v1")
        app.include_router(router, include_in_schema=False)
    return app
