"""The bundled sample scenes: a list, and each as a whole-body request ready to submit (the viewer's samples)."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from service.api.deps import get_bundle
from service.api.errors import error_response
from service.runtime import ModelBundle
from service.schemas.common import ErrorResponse
from service.schemas.samples import SampleList
from service.schemas.wholebody import WholeBodyRequest
from service.usecases import samples as use_case

router = APIRouter(tags=["samples"])


@router.get("/samples", response_model=SampleList, operation_id="listSamples", summary="The bundled sample scenes")
async def list_samples(bundle: ModelBundle = Depends(get_bundle)) -> dict:
    return {"samples": await asyncio.to_thread(use_case.list_samples, bundle)}


@router.get("/samples/{name}", response_model=WholeBodyRequest, response_model_exclude_unset=True,
            responses={404: {"model": ErrorResponse, "description": "No such sample"}}, operation_id="getSample",
            summary="A sample scene as a whole-body request (object and receptacle as base64 PLY, right hand)")
async def get_sample(name: str, bundle: ModelBundle = Depends(get_bundle)) -> dict | JSONResponse:
    if name not in use_case.SAMPLES:
        return error_response(404, "sample_not_found", f"there is no sample {name!r}",
                              {"samples": sorted(use_case.SAMPLES)})
    return await asyncio.to_thread(use_case.sample_request, bundle, name)
