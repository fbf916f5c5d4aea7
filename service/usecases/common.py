"""Rules every use case follows: the sample limit, the seed, mesh limits from settings, the models behind a result."""

from __future__ import annotations

import secrets
from collections.abc import Collection

from service.core.bundle import ModelBundle
from service.core.errors import CoreError
from service.core.geometry.mesh import MeshLimits
from service.schemas.common import SEED_MAX
from service.settings import Settings

# Jobs' requests were validated against the service's limits when they were submitted.
STORED_LIMITS = MeshLimits(max_vertices=2**62, max_faces=2**62, max_bytes=2**62)
STORED_MAX_SAMPLES = 2**62


def check_num_samples(num_samples: int, limit: int, limit_text: str = "the limit is") -> None:
    """Reject a request for more than ``limit`` samples (``too_many_samples``, 422)."""
    if num_samples > limit:
        raise CoreError(f"num_samples is {num_samples}; {limit_text} {limit}", field="num_samples",
                        code="too_many_samples")


def request_seed(seed: int | None) -> int:
    """The request's seed, or a random one in the schemas' range (0..SEED_MAX), reported back to the client."""
    return seed if seed is not None else secrets.randbelow(SEED_MAX + 1)


def job_seed(seed: int | None, job_id: str) -> int:
    """The request's seed, or one derived from the job id, so that a retried job repeats its first attempt."""
    return seed if seed is not None else int(job_id[:8], 16)


def mesh_limits(settings: Settings) -> MeshLimits:
    """The mesh size limits of this deployment."""
    return MeshLimits(max_vertices=settings.max_mesh_vertices, max_faces=settings.max_mesh_faces,
                      max_bytes=settings.max_mesh_bytes)


def models_used(bundle: ModelBundle, networks: Collection[str], body_models: Collection[str]) -> list[dict]:
    """The loaded networks named in ``networks`` and the body assets with ids in ``body_models``, with provenance
    and checksums, in the bundle's order."""
    out = []
    for a in bundle.describe():
        network = a["kind"] == "network" and a["id"].split("-", 1)[-1] in networks
        if network or a["id"] in body_models:
            out.append({"id": a["id"], "kind": a["kind"], "provenance": a["provenance"], "sha256": a["sha256"]})
    return out
