"""Schemas of ``POST /v1/grasp``."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from service.schemas.bodies import ManoOut
from service.schemas.common import REQUEST, Hand, Integer, ObjectIn, ReceptacleIn, Seed, TimingMs, Vec3
from service.schemas.jobs import JobOut


class GraspRequest(BaseModel):
    model_config = REQUEST

    object: ObjectIn
    receptacle: ReceptacleIn | None = Field(
        None, description="What the object rests on; without `approach_direction`, directions are sampled from "
                          "its ReachingField.")
    hand: Hand = "right"
    approach_direction: Vec3 | None = Field(
        None, description="Unit vector from the object centre towards where the hand comes from (world frame). "
                          "Without it: ReachingField samples when a receptacle is given, else uniform directions.")
    num_samples: Integer = Field(1, ge=1, description="Grasps to generate (at most `GRASP_MAX_SYNC_SAMPLES` here, "
                             "`GRASP_MAX_SAMPLES` as a job).")
    seed: Seed | None = Field(None, description="Makes the grasps reproducible.")
    refine: bool = Field(True, description="Run RefineNet (3 iterations) after CGrasp.")
    polish: bool = Field(True, description="Run the short test-time contact/penetration polish.")
    network: Literal["cgrasp", "cgrasp_baseline"] = Field(
        "cgrasp", description="`cgrasp`: direction-conditioned. `cgrasp_baseline`: the same network trained "
                              "without the direction (GrabNet-like; ignores the requested direction).")
    metrics_depth: bool = Field(
        False, description="Also compute each grasp's `penetration_depth_mm` (the translation along the approach "
                           "direction that clears every penetration, DESIGN §7). It is found by sphere tracing and "
                           "costs tens of ms per penetrating grasp; without it the field is null.")


class GraspMetricsOut(BaseModel):
    contact_ratio: float = Field(description="Fraction of hand vertices within 1 mm of the object (or inside).")
    penetration_pct: float = Field(description="% of hand vertices more than 1 mm inside the object.")
    max_depth_mm: float = Field(description="Deepest hand vertex inside the object, mm.")
    penetration_depth_mm: float | None = Field(
        None, description="Smallest translation along the approach direction that clears every penetration, mm; "
                          "null unless the request set `metrics_depth`.")


class GraspOut(BaseModel):
    hand: Hand
    mano: ManoOut
    approach_direction: Vec3 = Field(description="The requested (or sampled) approach direction.")
    palm_direction: Vec3 = Field(description="Achieved palm direction: out of the palm, towards the object.")
    direction_error_deg: float = Field(description="Angle between the palm direction and −approach_direction.")
    metrics: GraspMetricsOut


class GraspResponse(BaseModel):
    grasps: list[GraspOut]
    direction_source: Literal["given", "reaching_field", "uniform"]
    models: dict = Field(description="Ids of the networks and hand model used.")
    sdf: dict = Field(description="How the object's signed distance was computed: `method` (ray_parity for "
                                  "watertight meshes, with winding numbers where closed parts overlap; "
                                  "(fast_)winding_number otherwise), `watertight`, repairs. Distances are to the "
                                  "faces that bound the solid: faces buried inside overlapping parts are left out.")
    stats: dict = Field(default_factory=dict, description="Seed used, object repairs and cache use.")
    timing_ms: TimingMs


class GraspJobRequest(GraspRequest):
    """``POST /v1/grasp-jobs``: a grasp request run as a job (up to ``GRASP_MAX_SAMPLES`` grasps)."""


class GraspJobOut(JobOut):
    """A grasp job; ``result`` once it has succeeded."""

    result: GraspResponse | None = None
