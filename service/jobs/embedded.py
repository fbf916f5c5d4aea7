"""The embedded job backend: SQLite records under ``GRASP_DATA_DIR`` and worker processes the service starts.

A supervisor thread in the service keeps ``workers`` processes alive, re-queues the job of a worker that died (at
most ``max_attempts`` attempts, then the job fails with the reason), and deletes finished jobs after their TTL. On
start it recovers jobs left running by a service that died. Nothing is lost and nothing stays ``running``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from service.jobs.backend import JobRecord, QueueFull, QuotaExceeded
from service.jobs.identity import pid_alive
from service.jobs.states import JobStatus
from service.jobs.store import JobStore

log = logging.getLogger("service.jobs")


def _worker_process(db_path: str, handler_specs: dict[str, str], bundle_factory: Callable[[], Any], stop,
                    parent_pid: int) -> None:
    from service.jobs.worker import run_worker

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    run_worker(db_path, handler_specs, bundle_factory=bundle_factory, stop=stop, parent_pid=parent_pid)


class EmbeddedBackend:
    """Job queue in one SQLite file, served by worker processes of this service (and any `grasp-service worker`).

    ``handler_specs`` maps job kinds to ``"module:function"`` handlers; each worker process calls the picklable
    ``bundle_factory`` once at its start, and its handlers get the result as ``ctx.bundle``."""

    def __init__(self, data_dir: str | Path, handler_specs: dict[str, str], *, bundle_factory: Callable[[], Any],
                 workers: int = 1, queue_limit: int = 64, max_attempts: int = 3, result_ttl_s: float = 86400.0,
                 heartbeat_timeout_s: float = 30.0, supervise_every_s: float = 0.5,
                 owner_limit: int | None = None) -> None:
        self.db_path = Path(data_dir) / "jobs.sqlite3"
        self.store = JobStore(self.db_path)
        self.handler_specs = dict(handler_specs)
        self.workers = workers if self.handler_specs else 0  # nothing to run, no processes
        self.queue_limit = queue_limit
        self.owner_limit = owner_limit  # most jobs one owner may have queued or running (None: no cap)
        self.max_attempts = max_attempts
        self.result_ttl_s = result_ttl_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.bundle_factory = bundle_factory
        self.supervise_every_s = supervise_every_s
        self._ctx = mp.get_context("spawn")
        self._stop = self._ctx.Event()
        self._procs: list[mp.process.BaseProcess] = []
        self._supervisor: threading.Thread | None = None
        self._halt = threading.Event()
        self._host = socket.gethostname()

    # --- lifecycle -----------------------------------------------------------------------------------------

    def start(self) -> None:
        self.recover_orphans(startup=True)
        self.store.expire(self.result_ttl_s)
        for _ in range(self.workers):
            self._procs.append(self._spawn())
        self._supervisor = threading.Thread(target=self._supervise, name="job-supervisor", daemon=True)
        self._supervisor.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._halt.set()
        self._stop.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=timeout_s)
        deadline = time.monotonic() + 2.0
        for p in self._procs:
            p.join(timeout=max(0.0, deadline - time.monotonic()))
        for p in self._procs:
            if p.is_alive():
                p.terminate()
                p.join(timeout=timeout_s)
        mine = {p.pid for p in self._procs}
        for job_id, worker, _, _ in self.store.running():
            if self._pid_of(worker) in mine:
                self.store.recover(job_id, "the service stopped", self.max_attempts, count_attempt=False)
        self._procs = []
        self.store.close()

    def _spawn(self) -> mp.process.BaseProcess:
        p = self._ctx.Process(target=_worker_process, name="grasp-worker", daemon=True,
                              args=(str(self.db_path), self.handler_specs, self.bundle_factory, self._stop,
                                    os.getpid()))
        p.start()
        return p

    def _supervise(self) -> None:
        last_expiry = time.monotonic()
        while not self._halt.wait(self.supervise_every_s):
            try:
                for i, p in enumerate(self._procs):
                    if not p.is_alive() and not self._halt.is_set():
                        log.warning("worker pid %s exited with %s; starting another", p.pid, p.exitcode)
                        self._procs[i] = self._spawn()
                self.recover_orphans()
                if time.monotonic() - last_expiry > 60.0:
                    self.store.expire(self.result_ttl_s)
                    last_expiry = time.monotonic()
            except Exception:  # the supervisor must outlive a transient SQLite error
                log.exception("job supervisor pass failed")

    # --- recovery ------------------------------------------------------------------------------------------

    @staticmethod
    def _pid_of(worker: str | None) -> int | None:
        try:
            return int(worker.split(":")[1]) if worker else None
        except (IndexError, ValueError):
            return None

    def _orphaned(self, worker: str | None, heartbeat: float | None) -> str | None:
        """Why a running job has no live worker, or None if it may still be running."""
        host = worker.split(":")[0] if worker else None
        pid = self._pid_of(worker)
        if host == self._host and pid is not None and not pid_alive(pid):
            return f"worker {worker} died"
        if heartbeat is None or time.time() - heartbeat > self.heartbeat_timeout_s:
            return f"worker {worker} sent no heartbeat for {self.heartbeat_timeout_s:.0f} s"
        return None

    def recover_orphans(self, startup: bool = False) -> int:
        """Re-queue (or fail) running jobs whose worker is gone; returns how many."""
        n = 0
        for job_id, worker, heartbeat, _ in self.store.running():
            reason = self._orphaned(worker, heartbeat)
            if reason is None:
                continue
            status = self.store.recover(job_id, reason, self.max_attempts)
            if status is not None:
                n += 1
                log.warning("job %s: %s; now %s", job_id, reason, status)
        return n

    # --- the JobBackend interface --------------------------------------------------------------------------

    def submit(self, kind: str, request: dict, *, idempotency_key: str | None = None,
               owner: str | None = None) -> tuple[JobRecord, bool]:
        if kind not in self.handler_specs:
            raise ValueError(f"no handler for job kind {kind!r}")
        try:
            return self.store.submit(kind, request, idempotency_key=idempotency_key, max_depth=self.queue_limit,
                                     owner=owner, max_owner_active=self.owner_limit)
        except (QueueFull, QuotaExceeded) as over:
            per_job = self.store.median_duration(kind) or 5.0
            ahead = over.depth if isinstance(over, QueueFull) else 1  # a key's own next job frees a place
            over.retry_after_s = max(1, math.ceil(per_job * ahead / max(1, self.workers)))
            raise

    def get(self, job_id: str, *, owner: str | None = None, with_request: bool = True) -> JobRecord:
        return self.store.get(job_id, owner=owner, with_request=with_request)

    def version(self, job_id: str, *, owner: str | None = None) -> tuple[int, JobStatus]:
        return self.store.version(job_id, owner=owner)

    def list(self, *, status: JobStatus | None = None, limit: int = 50,
             owner: str | None = None) -> list[JobRecord]:
        return self.store.list(status=status, limit=limit, owner=owner)

    def cancel(self, job_id: str, *, owner: str | None = None) -> JobRecord:
        return self.store.cancel(job_id, owner=owner)

    def ready(self) -> bool:
        with contextlib.suppress(Exception):
            self.store.depth()
            return self.workers == 0 or any(p.is_alive() for p in self._procs)
        return False

    def counts(self) -> dict[str, int]:
        """Jobs by status (for the metrics)."""
        return self.store.counts()

    def worker_pids(self) -> list[int]:
        return [p.pid for p in self._procs if p.pid is not None]
