"""Schemas shared by several endpoints: meshes, poses, errors, timings.

Request models are strict (``REQUEST``): a boolean is ``true``/``false``, an integer is not a boolean or a string,
a number is not a string, as the OpenAPI document says; a generated client never sends what the service refuses as
malformed."""

from __future__ import annotations

from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictFloat, StrictInt, model_validator

REQUEST = ConfigDict(extra="forbid", strict=True)


def whole_number(value: object) -> object:
    """JSON Schema's integers include ``2.0``: a float without a fraction becomes an int; anything else is left to
    the strict int check, which refuses booleans, strings and fractions."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


# An integer field of a request (constraints go before the validator, so that the document shows them).
Integer = Annotated[int, BeforeValidator(whole_number)]
# A face index: the same rule, checked in pydantic-core (a Python validator per index would slow large inline meshes);
# a whole float stays a float until the use case makes an int64 array of it.
FaceIndex = Annotated[StrictInt | Annotated[StrictFloat, Field(multiple_of=1)], Field(union_mode="left_to_right")]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3, examples=[[0.0, 0.0, 1.0]])]
Hand = Literal["right", "left"]
# Seeds are 0..SEED_MAX: the request's, or one the service draws (service.usecases.common). 2**53 - 1 is the largest
# integer every JSON parser reads exactly (a double); past it, a document's bound cannot be checked by clients.
SEED_MAX = 2**53 - 1
Seed = Annotated[int, Field(ge=0, le=SEED_MAX), BeforeValidator(whole_number)]
MeshFormat = Literal["ply", "obj", "stl", "glb", "off"]
MESH_FORMATS = get_args(MeshFormat)
BASE64 = r"^[A-Za-z0-9+/]*={0,2}$"

_ROW = {"type": "array", "minItems": 3, "maxItems": 3}
INLINE_MESH = {
    "title": "InlineMesh", "type": "object", "additionalProperties": False, "required": ["vertices", "faces"],
    "properties": {
        "vertices": {"type": "array", "minItems": 3, "description": "V x 3 vertex positions in metres.",
                     "items": {**_ROW, "items": {"type": "number"}}},
        "faces": {"type": "array", "minItems": 1, "description": "F x 3 zero-based vertex indices of triangles "
                  "(each below V).", "items": {**_ROW, "items": {"type": "integer", "minimum": 0}}},
    },
}
ENCODED_MESH = {
    "title": "EncodedMesh", "type": "object", "additionalProperties": False, "required": ["data", "format"],
    "properties": {
        "data": {"type": "string", "contentEncoding": "base64", "pattern": BASE64,
                 "description": "Base64-encoded mesh file (standard alphabet, padded)."},
        "format": {"type": "string", "enum": list(MESH_FORMATS), "description": "Format of `data`."},
    },
}


def _mesh_schema(schema: dict[str, Any]) -> None:
    """The document's MeshIn: exactly one of the two forms, each closed, no nulls."""
    keep = {k: schema[k] for k in ("title", "description") if k in schema}
    schema.clear()
    schema.update(keep, oneOf=[INLINE_MESH, ENCODED_MESH])


class MeshIn(BaseModel):
    """A triangle mesh: inline ``vertices`` + ``faces``, or a base64 file in ``data`` with its ``format``."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=_mesh_schema)

    vertices: list[list[float]] | None = Field(None, description="V x 3 vertex positions in metres.")
    faces: list[list[FaceIndex]] | None = Field(None, description="F x 3 zero-based vertex indices of triangles.")
    data: str | None = Field(None, description="Base64-encoded mesh file.")
    format: MeshFormat | None = Field(None, description="Format of `data`.")

    @model_validator(mode="after")
    def _one_form(self) -> MeshIn:
        nulls = sorted(k for k in self.model_fields_set if getattr(self, k) is None)
        if nulls:
            raise ValueError(f"{', '.join(nulls)} must not be null: leave the field out")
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

    model_config = REQUEST

    translation: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    rotation: Annotated[list[Vec3], Field(min_length=3, max_length=3)] = Field(
        default_factory=lambda: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        description="3x3 rotation matrix, rows first.",
    )


class ObjectIn(BaseModel):
    """The object to grasp, optionally posed into the world frame."""

    model_config = REQUEST

    mesh: MeshIn
    pose: Pose | None = None


class ReceptacleIn(BaseModel):
    """What the object rests on (shelf, table, drawer), in the world frame."""

    model_config = REQUEST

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
