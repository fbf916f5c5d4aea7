"""Schemas of ``POST /v1/reaching-body``."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.bodies import Gender, PlausibilityOut, SmplxOut
from service.schemas.common import SEED_MAX, Hand, TimingMs, Vec3


class ReachingBodyRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    target: Vec3 = Field(description="World point (z-up, metres) the reaching wrist joint should be at; its height "
                                     "must lie in 0.05–2.0 m.", examples=[[0.4, 0.1, 1.0]])
    approach_direction: Vec3 = Field(
        description="Unit vector from the target towards where the hand comes from (a ReachingField ray); the "
                    "body's arm direction (wrist→elbow) should equal it. Not vertical: it sets where the body "
                    "stands.", examples=[[0.0, -0.94, 0.34]])
    hand: Hand = "right"
    gender: Gender = "neutral"
    betas: list[float] | None = Field(None, min_length=10, max_length=10, description="SMPL-X shape (default 0).")
    num_samples: int = Field(1, ge=1, description="Bodies to sample (at most the server's max_samples).")
    seed: int | None = Field(None, ge=0, le=SEED_MAX, description="Makes the bodies reproducible.")
    correct: bool = Field(True, description="Refine the network's body: lowest vertex on the floor, spine and arm "
                                            "steps that put the wrist on the target along the direction, then a "
                                            "stance step that steadies a body whose centre of mass is not well "
                                            "inside its base of support.")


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
