"""The job kinds this service runs: kind → ``"module:function"`` handler, imported by each worker process itself
(:mod:`service.jobs.worker`). The API and the `worker` command hand this registry to the queue."""

from __future__ import annotations

from service.usecases import wholebody

JOB_KINDS: dict[str, str] = {
    wholebody.KIND: "service.usecases.wholebody:wholebody_job",
}
