"""The job kinds this service runs: kind → ``"module:function"`` handler, imported by each worker process itself
(:mod:`service.jobs.worker`). The API and the `worker` command hand this registry to the queue."""

from __future__ import annotations

from service.usecases import grasp, reaching_body, wholebody

JOB_KINDS: dict[str, str] = {
    wholebody.KIND: "service.usecases.wholebody:wholebody_job",
    grasp.KIND: "service.usecases.grasp:grasp_job",
    reaching_body.KIND: "service.usecases.reaching_body:reaching_body_job",
}
