"""Schemas of ``POST /v1/wholebody`` and of the whole-body job result."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

from service.schemas.bodies import Gender, ManoOut, SmplxOut, betas_field, check_betas
from service.schemas.common import REQUEST, Hand, Integer, MeshIn, ObjectIn, ReceptacleIn, Seed, Vec3, whole_number
from service.schemas.jobs import JobOut


class OptimizationIn(BaseModel):
    """How hard to optimise: ``fast`` (default: early stopping, the body held on the floor, a hand-contact stage) or
    ``paper`` (800 + 700 Adam steps as published)."""

    model_config = REQUEST

    profile: Literal["fast", "paper"] = "fast"
    max_iterations: Annotated[int, Field(ge=1, le=5000), BeforeValidator(whole_number)] | None = Field(
        None, description="Cap on the iterations of each optimisation stage (a quick, rougher run).")


class WholeBodyRequest(BaseModel):
    """A whole-body grasp job: an object resting on a receptacle, the grasping hand, how many avatars."""

    model_config = REQUEST

    object: ObjectIn
    receptacle: ReceptacleIn
    obstacles: list[MeshIn] = Field(default_factory=list, max_length=64,
                                    description="Extra meshes the arm and body must avoid, like the receptacle.")
    hand: Hand = "right"
    num_samples: Integer = Field(1, ge=1, description="Avatars to synthesise, each from its own reaching direction.")
    seed: Seed | None = Field(None,
                             description="Makes the job reproducible; without it the job id picks one (reported).")
    gender: Gender = "neutral"
    betas: list[float] | None = betas_field()
    optimization: OptimizationIn = Field(default_factory=OptimizationIn)
    wait_s: float = Field(0.0, ge=0.0, le=60.0,
                          description="Wait up to this long for the job to finish; a finished job is answered "
                                      "200 with the job, otherwise 202. Not part of the job's request.")

    @field_validator("betas")
    @classmethod
    def _betas(cls, v: list[float] | None) -> list[float] | None:
        return check_betas(v)


class WholeBodySample(BaseModel):
    model_config = ConfigDict(extra="allow")

    smplx: SmplxOut
    mano: ManoOut
    approach_direction: Vec3 = Field(description="Unit vector from the object centre towards where the hand comes "
                                                 "from (the sampled ReachingField ray).")
    metrics: dict[str, Any] = Field(description="Body–receptacle and hand–object penetration %, contact ratio, hand "
                                                "match error, |lowest vertex z|, gaze angle, whether it touches, "
                                                "whether the grasping and the free arm's bones pass through the "
                                                "receptacle (`grasping_arm_through_receptacle`, "
                                                "`free_arm_through_receptacle`), and the body's plausibility: the "
                                                "fields of `PlausibilityOut` (balance, support, trunk lean, head "
                                                "clearance).")
    timings: dict[str, float] = Field(description="Milliseconds per stage (a batch's stages shared by its samples).")
    objective: float = Field(description="Final value of the optimisation objective.")
    translated_back: bool = Field(description="Whether the body was restarted 1 m back from the receptacle.")
    stepped_out_m: float = Field(0.0, description="How far the start body, found inside the receptacle, was first "
                                                  "moved out along its horizontal direction (metres; 0: not moved).")


class WholeBodyResult(BaseModel):
    """The ``result`` of a succeeded whole-body job."""

    model_config = ConfigDict(extra="allow")

    samples: list[WholeBodySample]
    seed: int = Field(description="The seed used (the request's, or the one the job id picked).")
    profile: str
    iterations: dict[str, Any] = Field(description="Optimisation iterations run per stage.")
    reaching_field: dict[str, Any] = Field(description="Statistics of the ReachingField the directions came from, "
                                                       "and how many samples took another direction because their "
                                                       "grasping arm passed through the receptacle: at the start "
                                                       "(`arm_through_redrawn`; `arm_through_kept`: no clear spare "
                                                       "found) and at the end (`arm_through_optimised_again`, "
                                                       "`arm_through_freed`).")
    models: list[dict[str, Any]] = Field(description="The networks and body assets used, with provenance.")
    timing_ms: dict[str, float]


class WholeBodyJobOut(JobOut):
    """A whole-body job; ``result`` once it has succeeded."""

    result: WholeBodyResult | None = None
