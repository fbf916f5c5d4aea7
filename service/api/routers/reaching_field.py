"""``POST /v1/reaching-field``: where can an arm reach this object from."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from service.api.deps import get_bundle, get_settings
from service.runtime import ModelBundle
from service.schemas.common import ERROR_RESPONSES
from service.schemas.reaching_field import ReachingFieldRequest, ReachingFieldResponse
from service.settings import Settings
from service.usecases import reaching_field as use_case
from service.usecases.common import mesh_limits

router = APIRouter(tags=["reaching field"])


@router.post("/reaching-field", response_model=ReachingFieldResponse, responses=ERROR_RESPONSES,
             operation_id="reachingField",
             summary="Sample reaching directions for an object on a receptacle")
def reaching_field(req: ReachingFieldRequest, bundle: ModelBundle = Depends(get_bundle),
                   settings: Settings = Depends(get_settings)) -> ReachingFieldResponse:
    return use_case.reaching_field(req, bundle, limits=mesh_limits(settings), max_samples=settings.max_samples)
