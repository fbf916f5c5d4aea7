"""The job kinds this service runs: kind → ``"module:function"`` handler (see :mod:`service.jobs.worker`)."""

from __future__ import annotations

JOB_KINDS: dict[str, str] = {
    "wholebody": "service.usecases.wholebody:wholebody",
}
