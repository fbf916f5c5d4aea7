"""Schemas of the bundled sample scenes (``GET /v1/samples``), which the viewer offers."""

from __future__ import annotations

from pydantic import BaseModel, Field


class SampleScene(BaseModel):
    name: str = Field(description="Id for `GET /v1/samples/{name}`.")
    title: str
    description: str
    object_faces: int
    receptacle_faces: int


class SampleList(BaseModel):
    samples: list[SampleScene]
