"""Errors raised by the core for bad input; the API layer maps each to an HTTP status and error code."""

from __future__ import annotations

from typing import Any


class CoreError(Exception):
    """Base class for input problems the caller can fix; ``code`` is stable, ``field`` names the culprit."""

    code: str = "invalid_input"

    def __init__(self, message: str, *, field: str | None = None, code: str | None = None,
                 details: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field
        if code is not None:
            self.code = code
        self.details = dict(details or {})
        if field is not None:
            self.details.setdefault("field", field)


class MeshError(CoreError):
    """A mesh that cannot be used: malformed, non-finite, degenerate or of implausible scale."""

    code = "invalid_mesh"


class MeshTooLarge(CoreError):
    """A mesh over the configured vertex, face or byte limit."""

    code = "mesh_too_large"


class Unreachable(CoreError):
    """No reaching direction survives a ReachingField filter; ``filter`` names the one that emptied the set."""

    code = "unreachable"

    def __init__(self, filter_name: str, counts: dict[str, int]) -> None:
        super().__init__(
            f"no reaching direction survives the {filter_name!r} filter",
            details={"filter": filter_name, "counts": counts},
        )
        self.filter_name = filter_name


class ModelUnavailable(CoreError):
    """A network the request needs has no checkpoint in this deployment (HTTP 503, not the caller's fault)."""

    code = "model_unavailable"
