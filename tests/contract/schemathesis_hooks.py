"""Checks the contract fuzzing adds to schemathesis's own (``SCHEMATHESIS_HOOKS=tests.contract.schemathesis_hooks``).

A schema-valid request may still be refused for what JSON Schema cannot say — a degenerate mesh, face indices past
the vertex count, an unreachable object, a direction that is not a unit vector — with a 422 and a named code
(docs/api.md, Errors); so ``positive_data_acceptance`` is told 422 is expected (schemathesis.toml), and
``schema_valid_is_not_malformed`` keeps the rest of its meaning: a schema-valid request is never refused as
malformed (``invalid_request``, ``malformed_json``). ``JobRoutesReached`` fails the run unless every job route was
reached with a real job, through the links from a submission."""

from __future__ import annotations

import schemathesis

MALFORMED = {"invalid_request", "malformed_json"}
JOB_OPERATIONS = ("GET /v1/jobs/{job_id}", "DELETE /v1/jobs/{job_id}", "GET /v1/jobs/{job_id}/events",
                  "GET /v1/jobs/{job_id}/scene.glb", "GET /v1/jobs/{job_id}/preview.png")


def _code(response) -> str | None:
    try:
        body = response.json()
    except Exception:
        return None
    error = body.get("error") if isinstance(body, dict) else None
    return error.get("code") if isinstance(error, dict) else None


@schemathesis.check
def schema_valid_is_not_malformed(ctx, response, case) -> bool | None:
    """A request the document calls valid is not answered ``invalid_request``/``malformed_json``."""
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive or response.status_code not in (400, 422):
        return None
    code = _code(response)
    if code in MALFORMED:
        raise AssertionError(f"a schema-valid request was refused as malformed ({response.status_code} {code}): "
                             f"{response.text[:300]}")
    return None


@schemathesis.check
def error_responses_name_a_code(ctx, response, case) -> bool | None:
    """Every 4xx carries the shared error envelope with a named code."""
    if 400 <= response.status_code < 500 and not _code(response):
        raise AssertionError(f"{response.status_code} without an error code: {response.text[:300]}")
    return None


@schemathesis.check
class JobRoutesReached:
    """The run reached each job route with a job that exists, i.e. through a submission's links: a 2xx, or the 409
    that only an existing job gets (cancelling a finished job, the scene of one that has not succeeded)."""

    def __init__(self) -> None:
        self.reached: set[str] = set()

    def after_response(self, ctx, response, case) -> None:
        if 200 <= response.status_code < 300 or response.status_code == 409:
            self.reached.add(case.operation.label)

    def after_run(self, ctx) -> None:
        missing = [label for label in JOB_OPERATIONS if label not in self.reached]
        if missing:
            raise AssertionError("no existing job reached (never a 2xx or 409): " + ", ".join(missing))
