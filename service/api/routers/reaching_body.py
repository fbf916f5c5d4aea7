"""``POST /v1/reaching-body``: SMPL-X bodies whose wrist reaches a point with the arm along a direction (CReach)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from service.api.deps import get_bundle, get_settings
from service.runtime import ModelBundle
from service.schemas.common import ERROR_RESPONSES
from service.schemas.reaching_body import ReachingBodyRequest, ReachingBodyResponse
from service.settings import Settings
from service.usecases import reaching_body as use_case

router = APIRouter(tags=["reaching body"])

RESPONSES = {**ERROR_RESPONSES, 503: {"model": ERROR_RESPONSES[422]["model"],
                                      "description": "No CReach checkpoint in this deployment"}}


@router.post("/reaching-body", response_model=ReachingBodyResponse, responses=RESPONSES,
             summary="Sample SMPL-X bodies reaching a point with a given arm direction")
def reaching_body(req: ReachingBodyRequest, bundle: ModelBundle = Depends(get_bundle),
                  settings: Settings = Depends(get_settings)) -> ReachingBodyResponse:
    return use_case.reaching_body(req, bundle, max_samples=settings.max_samples)
