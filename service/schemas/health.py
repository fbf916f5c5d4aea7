"""Schemas of the open health routes."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class HealthOut(BaseModel):
    status: Literal["ok"]
    version: str


class ReadyOut(BaseModel):
    """Readiness: every check true (200), or not yet (503, the same shape: not an error of the caller's)."""

    status: Literal["ready", "not_ready"]
    checks: dict[str, bool] = Field(description="Models loaded, ray engine, job queue.")
