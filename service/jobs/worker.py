"""The worker loop: claim a queued job, run its handler with progress and cancellation, store the outcome.

Handlers are named ``"module:function"`` so that worker processes (spawned, or `grasp-service worker`) import them
themselves; each is called as ``handler(request, ctx)`` and returns a JSON-able result, or raises :class:`JobFailed`
for a failure with a code (any other exception fails the job as ``internal_error``). :func:`execute` is that rule,
shared by the embedded loop here and the Celery task (:mod:`service.jobs.celery_worker`).
"""

from __future__ import annotations

import importlib
import logging
import os
import socket
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from service.heap import freeze_startup_heap
from service.jobs.backend import JobRecord, Progress
from service.jobs.states import JobStatus
from service.jobs.store import JobStore, as_json
from service.memory import release

log = logging.getLogger("service.jobs")

Handler = Callable[[dict, "JobContext"], Any]


class JobCancelled(Exception):
    """Raised inside a handler (by :meth:`JobContext.progress`) when the job was cancelled."""


class JobFailed(Exception):
    """Raised by a handler for an expected failure: the job fails with this code, message and details."""

    def __init__(self, code: str, message: str, details: Any = None) -> None:
        super().__init__(message)
        self.code, self.message, self.details = code, message, details


def worker_name() -> str:
    """``host:pid:nonce`` — the host and pid let a supervisor tell whether the worker is still alive."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


def load_handler(spec: str) -> Handler:
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


class ProgressStore(Protocol):
    """Where a running job's progress goes and its cancellation comes from (the SQLite store, a Redis lease)."""

    def progress(self, job_id: str, progress: Progress, worker: str) -> bool:
        """Record progress; returns whether the job should stop (cancelled)."""

    def cancel_requested(self, job_id: str) -> bool: ...


@dataclass
class JobContext:
    """What a handler gets besides its request: the process's models, progress reporting, cancellation."""

    job_id: str
    kind: str
    attempt: int
    bundle: Any
    store: ProgressStore
    worker: str
    min_interval_s: float = 0.2
    cancel_check_s: float = 0.05  # between writes, look for a cancellation at most this often
    _last_write: float = field(default=0.0, repr=False)
    _last_check: float = field(default=0.0, repr=False)
    _last_stage: str = field(default="", repr=False)

    def progress(self, stage: str, iteration: int, total: int) -> None:
        """Report progress (written at most every ``min_interval_s`` unless the stage changes); raises
        :class:`JobCancelled` when the job was cancelled (noticed within ``cancel_check_s``: an optimiser reports
        every iteration, and each look is a read of the store)."""
        now = time.monotonic()
        cancelled = False
        if stage != self._last_stage or iteration >= total or now - self._last_write >= self.min_interval_s:
            fraction = min(1.0, iteration / total) if total else 0.0
            cancelled = self.store.progress(self.job_id, Progress(stage, iteration, total, fraction), self.worker)
            self._last_write, self._last_check, self._last_stage = now, now, stage
        elif now - self._last_check >= self.cancel_check_s:
            cancelled = self.store.cancel_requested(self.job_id)
            self._last_check = now
        if cancelled:
            raise JobCancelled(self.job_id)


@dataclass
class Outcome:
    """How a handler ended: the final status and the result or error to store."""

    status: JobStatus
    result: Any = None
    error: dict | None = None


def execute(handler: Handler, job: JobRecord, ctx: JobContext) -> Outcome:
    """Run ``handler`` on the job's request: its JSON result, a cancellation, or a failure with a code."""
    try:
        return Outcome(JobStatus.SUCCEEDED, result=as_json(handler(job.request, ctx)))
    except JobCancelled:
        return Outcome(JobStatus.CANCELLED)
    except JobFailed as exc:
        return Outcome(JobStatus.FAILED, error={"code": exc.code, "message": exc.message, "details": exc.details})
    except Exception as exc:
        log.exception("job %s (%s) failed", job.job_id, job.kind)
        return Outcome(JobStatus.FAILED, error={"code": "internal_error", "message": f"{type(exc).__name__}: {exc}",
                                                "details": {"traceback": traceback.format_exc(limit=5)}})


def _heartbeat(store_path: Path, job_id: str, worker: str, done: threading.Event, parent: int,
               interval_s: float) -> None:
    store = JobStore(store_path)
    while not done.wait(interval_s):
        if parent and os.getppid() != parent:
            # The service that started this worker is gone: stop here, the next service re-queues the job.
            os._exit(3)
        store.heartbeat(job_id, worker)
    store.close()


def run_one(store: JobStore, handlers: dict[str, Handler], bundle: Any, worker: str, *,
            parent_pid: int = 0, heartbeat_s: float = 1.0) -> bool:
    """Claim and run one job; returns False when the queue had nothing for this worker."""
    job = store.claim(worker, list(handlers))
    if job is None:
        return False
    ctx = JobContext(job.job_id, job.kind, job.attempts, bundle, store, worker)
    done = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(store.path, job.job_id, worker, done, parent_pid, heartbeat_s),
                            daemon=True)
    beat.start()
    try:
        outcome = execute(handlers[job.kind], job, ctx)
        store.finish(job.job_id, worker, outcome.status, result=outcome.result, error=outcome.error)
    finally:
        done.set()
        beat.join(timeout=5)
        release()  # what the job allocated goes back to the system (service.memory)
    return True


def run_worker(db_path: str | Path, handler_specs: dict[str, str], *, bundle_factory: Callable[[], Any],
               stop: Any = None, poll_s: float = 0.02, parent_pid: int = 0) -> None:
    """Serve jobs until ``stop`` (an Event) is set or, when ``parent_pid`` is given, that parent dies; an idle worker
    looks for a queued job every ``poll_s`` (a cheap read: :meth:`JobStore.claim`)."""
    store = JobStore(db_path)
    handlers = {kind: load_handler(spec) for kind, spec in handler_specs.items()}
    bundle = bundle_factory()  # models load once per worker process
    freeze_startup_heap()  # (as the API process does: service.heap)
    worker = worker_name()
    log.info("worker %s serving %s", worker, ", ".join(handlers) or "nothing")
    while stop is None or not stop.is_set():
        if parent_pid and os.getppid() != parent_pid:
            break
        if not run_one(store, handlers, bundle, worker, parent_pid=parent_pid):
            time.sleep(poll_s)
    store.close()
