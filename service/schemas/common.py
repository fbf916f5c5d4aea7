"""Schemas shared by several endpoints: meshes, poses, errors, timings."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3, examples=[[0.0, 0.0, 1.0]])]
Hand = Literal["right", "left"]
SEED_MAX = 2**63 - 1  # seeds are 0..SEED_MAX: the request's, or one the service draws (service.usecases.common)


class MeshIn(BaseModel):
    """A triangle mesh: inline ``vertices`` + ``faces``, or a base64 file in ``data`` with its ``format``."""

    model_config = ConfigDict(extra="forbid")

    vertices: list[list[float]] | None = Field(None, description="V x 3 vertex positions in metres.")
    faces: list[list[int]] | None = Field(None, description="F x 3 zero-based vertex indices of triangles.")
    data: str | None = Field(None, description="Base64-encoded mesh file.")
    format: Literal["ply", "obj", "stl", "glb", "off"] | None = Field(None, description="Format of `data`.")

    @model_validator(mode="after")
    def _one_form(self) -> MeshIn:
        inline = self.vertices is not None or self.faces is not None
        encoded = self.data is not None or self.format is not None
        if inline and encoded:
            raise ValueError("give either vertices+faces or data+format, not both")
        if inline and (self.vertices is None or self.faces is None):
            raise ValueError("inline meshes need both vertices and faces")
        if encoded and (self.data is None or self.format is None):
            raise ValueError("encoded meshes need both data and format")
        if not inline and not encoded:
            raise ValueError("a mesh needs vertices+faces or data+format")
        return self


class Pose(BaseModel):
    """Rigid pose applied to a mesh: world = R·v + t."""

    model_config = ConfigDict(extra="forbid")

    translation: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    rotation: Annotated[list[Vec3], Field(min_length=3, max_length=3)] = Field(
        default_factory=lambda: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        description="3x3 rotation matrix, rows first.",
    )


class ObjectIn(BaseModel):
    """The object to grasp, optionally posed into the world frame."""

    model_config = ConfigDict(extra="forbid")

    mesh: MeshIn
    pose: Pose | None = None


class ReceptacleIn(BaseModel):
    """What the object rests on (shelf, table, drawer), in the world frame."""

    model_config = ConfigDict(extra="forbid")

    mesh: MeshIn


class ErrorBody(BaseModel):
    code: str = Field(description="Stable machine-readable error code.")
    message: str
    details: Any = None


class ErrorResponse(BaseModel):
    """The error model of every failure."""

    error: ErrorBody


class TimingMs(BaseModel):
    """Server-side timings in milliseconds; ``total`` covers the whole request handling."""

    model_config = ConfigDict(extra="allow")

    total: float


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorResponse, "description": "Malformed request body"},
    413: {"model": ErrorResponse, "description": "Request body or a mesh over the configured limits"},
    422: {"model": ErrorResponse, "description": "Invalid input, or nothing reachable"},
}
