"""Body and hand parameters as the API returns them (DESIGN §3): world-frame SMPL-X and MANO, axis-angle."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.common import Hand, Vec3

Gender = Literal["neutral", "female", "male"]


class SmplxOut(BaseModel):
    """World-frame SMPL-X parameters (axis-angle, ``use_pca=False``, ``flat_hand_mean=True``)."""

    model_config = ConfigDict(extra="allow")

    betas: list[float]
    global_orient: Vec3
    body_pose: list[float]
    left_hand_pose: list[float]
    right_hand_pose: list[float]
    jaw_pose: Vec3
    leye_pose: Vec3
    reye_pose: Vec3
    expression: list[float]
    transl: Vec3
    gender: Gender
    body_model: str


class ManoOut(BaseModel):
    """MANO parameters in the world frame of the request (axis-angle, `use_pca=False`, `flat_hand_mean=True`)."""

    global_orient: Vec3
    hand_pose: list[float] = Field(min_length=45, max_length=45)
    transl: Vec3
    betas: list[float] = Field(min_length=10, max_length=10)
    side: Hand
    body_model: str = Field(description="Asset id of the MANO model these parameters are for.")
