"""Schemas of ``POST /v1/reaching-field``."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from service.schemas.common import REQUEST, Hand, Integer, MeshIn, ObjectIn, ReceptacleIn, Seed, TimingMs, Vec3


class ReachingFieldRequest(BaseModel):
    model_config = REQUEST

    object: ObjectIn
    receptacle: ReceptacleIn | None = None
    obstacles: list[MeshIn] = Field(default_factory=list, max_length=64,
                                    description="Extra meshes that block rays like the receptacle.")
    hand: Hand = "right"
    num_samples: Integer = Field(1, ge=1, description="Directions to sample (with replacement).")
    seed: Seed | None = Field(None, description="Makes the samples reproducible.")
    return_field: bool = Field(False, description="Also return every surviving direction and its probability.")
    checks: Literal["rays", "volumetric"] = Field(
        "rays", description="`rays`: the paper's thin rays. `volumetric`: body cylinder and arm capsule (fcl).")
    grid: Literal["sphere", "fibonacci"] = Field(
        "sphere", description="`sphere`: the reference's 762-ray UV sphere. `fibonacci`: a uniform grid.")
    grid_size: Integer = Field(762, ge=16, le=20000, description="Number of Fibonacci directions.")


class DirectionSample(BaseModel):
    direction: Vec3 = Field(description="Unit vector from the object centre towards where the hand comes from.")
    horizontal_direction: Vec3 = Field(description="Its unit projection on the floor (z = 0).")
    probability: float = Field(description="Probability of this direction in the field.")


class FieldOut(BaseModel):
    directions: list[Vec3]
    probabilities: list[float]


class ReachingFieldResponse(BaseModel):
    samples: list[DirectionSample]
    field: FieldOut | None = None
    stats: dict = Field(description="Per-filter counts, rays cast, mesh repairs, cache use and the seed used.")
    timing_ms: TimingMs
