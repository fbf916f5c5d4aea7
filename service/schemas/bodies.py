"""Body and hand parameters as the API returns them (DESIGN §3): world-frame SMPL-X and MANO, axis-angle."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.schemas.common import Hand, Vec3

Gender = Literal["neutral", "female", "male"]
BETAS = 10
BETA_LIMIT = 5.0  # shape coefficients are standard deviations; beyond ±5 bodies are not human


def betas_field() -> Any:
    """The optional ``betas`` field of a request that names a body."""
    return Field(None, description=f"{BETAS} SMPL-X shape coefficients (default: zeros).",
                 json_schema_extra={"minItems": BETAS, "maxItems": BETAS, "items": {
                     "type": "number", "minimum": -BETA_LIMIT, "maximum": BETA_LIMIT}})


def check_betas(v: list[float] | None) -> list[float] | None:
    """``betas``, or ValueError unless it has ``BETAS`` finite values within ±``BETA_LIMIT``."""
    if v is None:
        return v
    if len(v) != BETAS:
        raise ValueError(f"betas needs exactly {BETAS} values, got {len(v)}")
    if not all(abs(b) <= BETA_LIMIT for b in v):  # also rejects NaN
        raise ValueError(f"betas must be finite and within ±{BETA_LIMIT}")
    return v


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


class PlausibilityOut(BaseModel):
    """Could a person stand there (DESIGN §7): balance, support, trunk lean and head clearance of a posed body."""

    centre_of_mass_m: Vec3 = Field(description="Volumetric centroid of the posed mesh at uniform density.")
    balance_margin_cm: float | None = Field(
        description="Signed distance of the centre of mass's floor projection to the boundary of the base of support "
                    "(hull of the vertices within 2 cm of the floor), positive inside; null with no such vertex.")
    balanced: bool = Field(description="Whether the balance margin is ≥ 0.")
    centre_of_pressure_distance_cm: float | None = Field(
        description="Floor distance of the centre of mass from IPMAN's centre of pressure (vertices up to 10 cm "
                    "high, weighted exp(−100·h)); null with no such vertex.")
    left_leg_supported: bool = Field(description="The left leg's lowest vertex is within 3 cm of the floor.")
    right_leg_supported: bool = Field(description="The right leg's lowest vertex is within 3 cm of the floor.")
    trunk_lean_deg: float = Field(description="Angle between the pelvis→neck joint vector and the vertical.")
    head_in_receptacle_share: float | None = Field(
        None, description="Share of head vertices inside the receptacle's convex hull (whole-body results only).")
