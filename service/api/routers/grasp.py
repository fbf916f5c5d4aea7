"""``POST /v1/grasp``: MANO grasps of an object with a controllable palm direction (CGrasp + RefineNet + polish)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from service.api.deps import get_bundle, get_settings
from service.runtime import ModelBundle
from service.schemas.common import ERROR_RESPONSES, ErrorResponse
from service.schemas.grasp import GraspRequest, GraspResponse
from service.settings import Settings
from service.usecases import grasp as use_case
from service.usecases.common import mesh_limits

router = APIRouter(tags=["grasp"])

RESPONSES = {**ERROR_RESPONSES, 503: {"model": ErrorResponse, "description": "A network checkpoint is missing"}}


@router.post("/grasp", response_model=GraspResponse, responses=RESPONSES,
             summary="Generate MANO grasps of an object from a requested approach direction")
def grasp(req: GraspRequest, bundle: ModelBundle = Depends(get_bundle),
          settings: Settings = Depends(get_settings)) -> GraspResponse:
    return use_case.grasp(req, bundle, limits=mesh_limits(settings), max_samples=settings.max_samples)
