"""The CReach stage: SMPL-X bodies reaching a target with a requested arm direction, right or left arm."""

from service.core.reach.pipeline import ReachResult, body_model_id, measure_reach, reaching_bodies

__all__ = ["ReachResult", "body_model_id", "measure_reach", "reaching_bodies"]
