"""Liveness, readiness and the list of loaded models."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse

from service import __version__
from service.api.deps import get_bundle
from service.runtime import ModelBundle
from service.schemas.health import HealthOut, ReadyOut

router = APIRouter(tags=["health"])
models_router = APIRouter(tags=["models"])


@router.get("/healthz", summary="Process is alive (no key needed)", operation_id="healthz", response_model=HealthOut)
def healthz() -> dict:
    return {"status": "ok", "version": __version__}


@router.get("/readyz", summary="Models loaded and geometry engine available (no key needed)", operation_id="readyz",
            response_model=ReadyOut, responses={503: {"model": ReadyOut, "description": "Not ready"}})
def readyz(request: Request, bundle: ModelBundle = Depends(get_bundle)) -> JSONResponse:
    checks = {**bundle.readiness(), "queue": request.app.state.jobs.ready()}
    ready = all(checks.values())
    return JSONResponse(status_code=200 if ready else 503,
                        content={"status": "ready" if ready else "not_ready", "checks": checks})


@models_router.get("/models", summary="Loaded assets with ids, provenance and checksums", operation_id="models")
def models(bundle: ModelBundle = Depends(get_bundle)) -> dict:
    return {"models": bundle.describe(), "device": bundle.device}  # (the device: torch comes in if it was not yet)
