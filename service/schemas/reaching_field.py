"""Schemas of ``POST /v1/reaching-field``."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

from service.schemas.bodies import Gender, betas_field, check_betas
from service.schemas.common import REQUEST, Hand, Integer, MeshIn, ObjectIn, ReceptacleIn, Seed, TimingMs, Vec3

BODY_HEIGHT_M = (0.8, 2.5)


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
    body_reach: bool = Field(
        True, description="Keep only the directions from whose standing place a balanced body of the given size can "
                          "reach the object, weighted by how many ways it can (`stats.dropped` counts the others by "
                          "reason); `false` gives the paper's field.")
    gender: Gender = Field("neutral", description="The body the standing places are for, as in a whole-body job.")
    betas: list[float] | None = betas_field()
    body_height_m: float | None = Field(
        None, ge=BODY_HEIGHT_M[0], le=BODY_HEIGHT_M[1],
        description="The body's height instead of `betas`: the default shape scaled to it.")

    @field_validator("betas")
    @classmethod
    def _betas(cls, v: list[float] | None) -> list[float] | None:
        return check_betas(v)

    @model_validator(mode="after")
    def _one_size(self) -> ReachingFieldRequest:
        if self.betas is not None and self.body_height_m is not None:
            raise ValueError("give betas or body_height_m, not both")
        return self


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
    stats: dict = Field(description="Per-filter counts (`counts.body_reach`: directions left by the standing-place "
                                    "stage), directions dropped per reason (`dropped`: `too_high_for_body`, "
                                    "`too_low_balanced`, `too_far_for_body`), the body they were for (`body`), "
                                    "whether every direction would have gone (`body_reach_fallback`), how many kept "
                                    "directions the reach data had no verdict on (`body_reach_unjudged`), rays cast, "
                                    "mesh repairs, cache use and the seed used.")
    timing_ms: TimingMs
