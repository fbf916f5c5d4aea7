"""Job handlers used by the queue tests (imported by worker processes as ``tests.helpers.job_kinds:NAME``)."""

from __future__ import annotations

import os
import socket
import time

TEST_KINDS = {
    "count": "tests.helpers.job_kinds:count",
    "fail": "tests.helpers.job_kinds:fail",
    "crash_once": "tests.helpers.job_kinds:crash_once",
    "crash": "tests.helpers.job_kinds:crash",
}


def count(request: dict, ctx) -> dict:
    """Count to ``n``, ``sleep`` seconds a step, reporting progress each step."""
    n = int(request.get("n", 10))
    for i in range(n):
        time.sleep(float(request.get("sleep", 0.01)))
        ctx.progress("counting", i + 1, n)
    return {"counted": n, "attempt": ctx.attempt, "pid": os.getpid(), "host": socket.gethostname(),
            "bundle": type(ctx.bundle).__name__}


def fail(request: dict, ctx) -> dict:
    ctx.progress("failing", 0, 1)
    raise ValueError("this job always fails")


def crash_once(request: dict, ctx) -> dict:
    """The worker process dies during the first attempt; the retry succeeds."""
    ctx.progress("crashing", 0, 1)
    if ctx.attempt == 1:
        os._exit(17)
    return {"attempt": ctx.attempt}


def crash(request: dict, ctx) -> dict:
    ctx.progress("crashing", 0, 1)
    os._exit(17)
