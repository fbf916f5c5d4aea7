"""Schemas of ``POST /v1/reaching-body``."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from service.schemas.bodies import Gender, PlausibilityOut, SmplxOut
from service.schemas.common import REQUEST, Hand, Integer, Seed, TimingMs, Vec3
from service.schemas.jobs import JobOut

REACH_HEIGHT_M = (0.05, 2.0)  # the wrist heights CReach was trained on
WORLD_EXTENT_M = 1.0e4  # |x| and |y| of a target: past this the float32 body model loses millimetres (and overflows)
_NUMBER = {"type": "number", "minimum": -WORLD_EXTENT_M, "maximum": WORLD_EXTENT_M}
_UNIT = {"type": "number", "minimum": -1.0, "maximum": 1.0}


class ReachingBodyRequest(BaseModel):
    model_config = REQUEST

    target: Vec3 = Field(description="World point (z-up, metres) the reaching wrist joint should be at; its height "
                                     "must lie in 0.05–2.0 m, x and y within ±10 km.", examples=[[0.4, 0.1, 1.0]],
                         json_schema_extra={"prefixItems": [_NUMBER, _NUMBER, {
                             "type": "number", "minimum": REACH_HEIGHT_M[0], "maximum": REACH_HEIGHT_M[1]}]})
    approach_direction: Vec3 = Field(
        description="Unit vector from the target towards where the hand comes from (a ReachingField ray); the "
                    "body's arm direction (wrist→elbow) should equal it. Not vertical: it sets where the body "
                    "stands.", examples=[[0.0, -0.94, 0.34]], json_schema_extra={"items": _UNIT})
    hand: Hand = "right"
    gender: Gender = "neutral"
    betas: list[float] | None = Field(None, min_length=10, max_length=10, description="SMPL-X shape (default 0).")
    num_samples: Integer = Field(1, ge=1, description="Bodies to sample (at most `GRASP_MAX_SYNC_SAMPLES` here, "
                             "`GRASP_MAX_SAMPLES` as a job).")
    seed: Seed | None = Field(None, description="Makes the bodies reproducible.")
    correct: bool = Field(True, description="Refine the network's body: lowest vertex on the floor, spine and arm "
                                            "steps that put the wrist on the target along the direction, then a "
                                            "stance step that steadies a body whose centre of mass is not well "
                                            "inside its base of support; a body still unbalanced is drawn again "
                                            "from up to two new latents.")


class ReachingBodyOut(BaseModel):
    smplx: SmplxOut
    arm_direction: Vec3 = Field(description="Achieved unit wrist→elbow vector of the reaching arm.")
    direction_error_deg: float = Field(description="Angle between the achieved and the requested arm direction.")
    wrist_error_m: float = Field(description="Distance of the reaching wrist joint from the target.")
    lowest_vertex_z_m: float = Field(description="Height of the body's lowest vertex (0 = standing on the floor).")
    plausibility: PlausibilityOut


class ReachingBodyResponse(BaseModel):
    bodies: list[ReachingBodyOut]
    seed: int = Field(description="The seed used (the request's, or a random one).")
    models: list[dict[str, Any]] = Field(description="The network and body asset used, with provenance and checksums.")
    timing_ms: TimingMs


class ReachingBodyJobRequest(ReachingBodyRequest):
    """``POST /v1/reaching-body-jobs``: a reaching-body request run as a job (up to ``GRASP_MAX_SAMPLES`` bodies)."""


class ReachingBodyJobOut(JobOut):
    """A reaching-body job; ``result`` once it has succeeded."""

    result: ReachingBodyResponse | None = None
