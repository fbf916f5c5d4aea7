"""Job records in SQLite (WAL mode): the one place job state changes, each change a guarded transition.

Every process (API, embedded workers, ``grasp-service worker``) opens its own connection to the same file; SQLite's
locking serialises writers and WAL lets readers go on while a worker writes progress.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from service.jobs.backend import (
    IdempotencyConflict,
    JobFinished,
    JobNotFound,
    JobRecord,
    Progress,
    QueueFull,
    QuotaExceeded,
)
from service.jobs.states import FINAL, JobStatus

COLUMNS = """
    job_id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    status TEXT NOT NULL,
    request TEXT NOT NULL,
    request_hash TEXT NOT NULL,
    idempotency_key TEXT,
    owner TEXT NOT NULL DEFAULT '',
    progress TEXT NOT NULL,
    result TEXT,
    error TEXT,
    attempts INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    worker TEXT,
    heartbeat REAL,
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    finished_ts REAL,
    version INTEGER NOT NULL DEFAULT 0,
    seq INTEGER
"""
SCHEMA = f"""
CREATE TABLE IF NOT EXISTS jobs ({COLUMNS});
CREATE TABLE IF NOT EXISTS requests (job_id TEXT PRIMARY KEY, request TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS durations (kind TEXT NOT NULL, seconds REAL NOT NULL, finished_ts REAL NOT NULL);
"""
# A job's request lives in ``requests``, not in its ``jobs`` row (whose ``request`` is then ''): SQLite rewrites a
# whole row on every update, and a whole-body request holds its meshes, so each progress write would copy them
# (a 50k-face receptacle: 10 ms a write instead of 2). Rows of older files keep their request in ``jobs.request``.
WITH_REQUEST = "jobs.*, COALESCE(requests.request, jobs.request) AS request_json FROM jobs LEFT JOIN requests USING " \
               "(job_id)"
# An Idempotency-Key is unique per owner (the API key's name; '' when keys are off).
INDEXES = """
CREATE INDEX IF NOT EXISTS jobs_by_status ON jobs (status, seq);
CREATE INDEX IF NOT EXISTS jobs_by_owner ON jobs (owner, status, seq);
CREATE UNIQUE INDEX IF NOT EXISTS jobs_idempotency ON jobs (owner, idempotency_key);
"""
# What a job list or a poll reads: every column but the request (a whole-body request holds its meshes).
LIST_COLUMNS = ("job_id, kind, status, progress, result, error, attempts, created_at, started_at, finished_at, "
                "version, owner")
# Columns of the first schema (before owners), copied over when an older file is opened.
V1_COLUMNS = ("job_id, kind, status, request, request_hash, idempotency_key, progress, result, error, attempts, "
              "cancel_requested, worker, heartbeat, created_at, started_at, finished_at, finished_ts, version, seq")


def now_iso() -> str:
    """Current UTC time as ISO-8601 with milliseconds and a Z."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def request_hash(kind: str, request: dict) -> str:
    return hashlib.blake2b(f"{kind}:".encode() + json.dumps(request, sort_keys=True).encode(),
                           digest_size=16).hexdigest()


class JobStore:
    """Thread-safe access to the job table of one SQLite file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self._db().executescript(SCHEMA)
        self._migrate()
        self._db().executescript(INDEXES)

    def _migrate(self) -> None:
        """A file written before jobs had owners: rebuild the table with the ``owner`` column (its jobs have none)
        and without the old file-wide UNIQUE on ``idempotency_key``."""
        if "owner" in self._columns():
            return
        with self._tx() as db:
            if "owner" in self._columns():  # another process migrated it meanwhile
                return
            db.execute("ALTER TABLE jobs RENAME TO jobs_v1")
            db.execute(f"CREATE TABLE jobs ({COLUMNS})")
            db.execute(f"INSERT INTO jobs ({V1_COLUMNS}) SELECT {V1_COLUMNS} FROM jobs_v1")
            db.execute("DROP TABLE jobs_v1")

    def _columns(self) -> set[str]:
        return {row[1] for row in self._db().execute("PRAGMA table_info(jobs)")}

    def _db(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")
            db.execute("PRAGMA busy_timeout=30000")
            self._local.db = db
        return db

    class _Tx:
        def __init__(self, db: sqlite3.Connection) -> None:
            self.db = db

        def __enter__(self) -> sqlite3.Connection:
            self.db.execute("BEGIN IMMEDIATE")
            return self.db

        def __exit__(self, exc_type, exc, tb) -> None:
            self.db.execute("ROLLBACK" if exc_type else "COMMIT")

    def _tx(self) -> _Tx:
        return self._Tx(self._db())

    # --- reading -------------------------------------------------------------------------------------------

    @staticmethod
    def _record(row: sqlite3.Row, *, with_request: bool = True) -> JobRecord:
        """The record of a row (read without its request: ``with_request=False``, ``request`` is ``{}``)."""
        return JobRecord(
            job_id=row["job_id"], kind=row["kind"], status=JobStatus(row["status"]),
            request=json.loads(row["request_json"]) if with_request else {},
            progress=Progress(**json.loads(row["progress"])),
            result=json.loads(row["result"]) if row["result"] is not None else None,
            error=json.loads(row["error"]) if row["error"] is not None else None,
            attempts=row["attempts"], created_at=row["created_at"], started_at=row["started_at"],
            finished_at=row["finished_at"], version=row["version"], owner=row["owner"],
        )

    def get(self, job_id: str, *, owner: str | None = None, with_request: bool = True) -> JobRecord:
        """The job (without its request: ``with_request=False``); with ``owner``, only if that owner submitted it
        (else :class:`JobNotFound`, as if absent)."""
        source = WITH_REQUEST if with_request else f"{LIST_COLUMNS} FROM jobs"
        row = self._db().execute(f"SELECT {source} WHERE job_id = ? AND (? IS NULL OR owner = ?)",
                                 (job_id, owner, owner)).fetchone()
        if row is None:
            raise JobNotFound(job_id)
        return self._record(row, with_request=with_request)

    def version(self, job_id: str, *, owner: str | None = None) -> tuple[int, JobStatus]:
        """Cheap poll for event streams: the record's version and status."""
        row = self._db().execute("SELECT version, status FROM jobs WHERE job_id = ? AND (? IS NULL OR owner = ?)",
                                 (job_id, owner, owner)).fetchone()
        if row is None:
            raise JobNotFound(job_id)
        return row["version"], JobStatus(row["status"])

    def list(self, *, status: JobStatus | None = None, limit: int = 50, owner: str | None = None) -> list[JobRecord]:
        """Newest first, without their requests; with ``owner``, only that owner's jobs."""
        rows = self._db().execute(
            f"SELECT {LIST_COLUMNS} FROM jobs WHERE (? IS NULL OR status = ?) AND (? IS NULL OR owner = ?) "
            "ORDER BY seq DESC LIMIT ?",
            (status and str(status), status and str(status), owner, owner, limit)).fetchall()
        return [self._record(r, with_request=False) for r in rows]

    def counts(self) -> dict[str, int]:
        """Number of jobs in each status."""
        return dict(self._db().execute("SELECT status, COUNT(*) FROM jobs GROUP BY status").fetchall())

    def depth(self) -> int:
        """Jobs waiting or running."""
        return self._db().execute("SELECT COUNT(*) FROM jobs WHERE status IN ('queued', 'running')").fetchone()[0]

    def median_duration(self, kind: str | None = None) -> float | None:
        """Median run time of recently finished jobs (seconds), for Retry-After estimates."""
        rows = self._db().execute(
            "SELECT seconds FROM durations WHERE (? IS NULL OR kind = ?) ORDER BY finished_ts DESC LIMIT 50",
            (kind, kind)).fetchall()
        if not rows:
            return None
        values = sorted(r[0] for r in rows)
        return values[len(values) // 2]

    def cancel_requested(self, job_id: str) -> bool:
        row = self._db().execute("SELECT cancel_requested FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
        return bool(row and row[0])

    def running(self) -> list[tuple[str, str | None, float | None, int]]:
        """(job_id, worker, heartbeat, attempts) of every running job."""
        rows = self._db().execute(
            "SELECT job_id, worker, heartbeat, attempts FROM jobs WHERE status = 'running'").fetchall()
        return [(r[0], r[1], r[2], r[3]) for r in rows]

    # --- writing -------------------------------------------------------------------------------------------

    def submit(self, kind: str, request: dict, *, idempotency_key: str | None = None,
               max_depth: int | None = None, owner: str | None = None,
               max_owner_active: int | None = None) -> tuple[JobRecord, bool]:
        """Insert a queued job of ``owner`` (or return its earlier one for the same Idempotency-Key and request).

        ``max_depth`` caps the jobs queued or running in all (:class:`QueueFull`), ``max_owner_active`` those of
        ``owner`` (:class:`QuotaExceeded`); both are counted in the insert's transaction."""
        digest = request_hash(kind, request)
        scope = owner or ""
        with self._tx() as db:
            if idempotency_key is not None:
                row = db.execute(f"SELECT {WITH_REQUEST} WHERE owner = ? AND idempotency_key = ?",
                                 (scope, idempotency_key)).fetchone()
                if row is not None:
                    if row["request_hash"] != digest:
                        raise IdempotencyConflict(idempotency_key)
                    return self._record(row), False
            if max_owner_active is not None and owner is not None:
                active = db.execute("SELECT COUNT(*) FROM jobs WHERE owner = ? AND status IN ('queued', 'running')",
                                    (owner,)).fetchone()[0]
                if active >= max_owner_active:
                    raise QuotaExceeded(active, max_owner_active, 0)
            if max_depth is not None:
                depth = db.execute("SELECT COUNT(*) FROM jobs WHERE status IN ('queued', 'running')").fetchone()[0]
                if depth >= max_depth:
                    raise QueueFull(depth, max_depth, 0)
            job_id = uuid.uuid4().hex
            seq = db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs").fetchone()[0]
            db.execute(
                "INSERT INTO jobs (job_id, kind, status, request, request_hash, idempotency_key, owner, progress, "
                "created_at, seq) VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?, ?)",
                (job_id, kind, "", digest, idempotency_key, scope, json.dumps(Progress().as_dict()), now_iso(), seq),
            )
            db.execute("INSERT INTO requests (job_id, request) VALUES (?, ?)", (job_id, json.dumps(request)))
        return self.get(job_id), True

    def claim(self, worker: str, kinds: list[str] | None = None) -> JobRecord | None:
        """Move the oldest queued job (of ``kinds``) to running for ``worker``; None when there is none. An idle
        worker's poll is one indexed read (WAL: it never waits for, nor blocks, a writer); only a queued job takes the
        write lock."""
        if self._db().execute("SELECT 1 FROM jobs WHERE status = 'queued' LIMIT 1").fetchone() is None:
            return None
        with self._tx() as db:
            if kinds is None:
                row = db.execute("SELECT job_id FROM jobs WHERE status = 'queued' ORDER BY seq LIMIT 1").fetchone()
            else:
                marks = ",".join("?" * len(kinds))
                row = db.execute(f"SELECT job_id FROM jobs WHERE status = 'queued' AND kind IN ({marks}) "
                                 "ORDER BY seq LIMIT 1", kinds).fetchone()
            if row is None:
                return None
            db.execute(
                "UPDATE jobs SET status = 'running', worker = ?, heartbeat = ?, attempts = attempts + 1, "
                "started_at = ?, progress = ?, version = version + 1 WHERE job_id = ?",
                (worker, time.time(), now_iso(), json.dumps(Progress("starting").as_dict()), row[0]),
            )
        return self.get(row[0])

    def progress(self, job_id: str, progress: Progress, worker: str) -> bool:
        """Record progress and a heartbeat; returns whether cancellation was requested."""
        with self._tx() as db:
            db.execute("UPDATE jobs SET progress = ?, heartbeat = ?, version = version + 1 "
                       "WHERE job_id = ? AND status = 'running' AND worker = ?",
                       (json.dumps(progress.as_dict()), time.time(), job_id, worker))
            row = db.execute("SELECT cancel_requested FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
        return bool(row and row[0])

    def heartbeat(self, job_id: str, worker: str) -> None:
        with self._tx() as db:
            db.execute("UPDATE jobs SET heartbeat = ? WHERE job_id = ? AND status = 'running' AND worker = ?",
                       (time.time(), job_id, worker))

    def finish(self, job_id: str, worker: str, status: JobStatus, *, result: Any = None,
               error: dict | None = None) -> bool:
        """Move a running job of ``worker`` to a final state; False if it is no longer that worker's."""
        assert status in FINAL
        ts = time.time()
        with self._tx() as db:
            row = db.execute("SELECT kind, started_at, progress FROM jobs WHERE job_id = ? AND status = 'running' "
                             "AND worker = ?", (job_id, worker)).fetchone()
            if row is None:
                return False
            progress = Progress(**json.loads(row["progress"]))
            if status == JobStatus.SUCCEEDED:
                progress = Progress("done", progress.total or 1, progress.total or 1, 1.0)
            else:
                progress.stage = str(status)
            db.execute(
                "UPDATE jobs SET status = ?, result = ?, error = ?, progress = ?, finished_at = ?, finished_ts = ?, "
                "worker = NULL, version = version + 1 WHERE job_id = ?",
                (str(status), json.dumps(result) if result is not None else None,
                 json.dumps(error) if error is not None else None, json.dumps(progress.as_dict()), now_iso(), ts,
                 job_id),
            )
            if status == JobStatus.SUCCEEDED and row["started_at"]:
                started = datetime.fromisoformat(row["started_at"].replace("Z", "+00:00")).timestamp()
                db.execute("INSERT INTO durations (kind, seconds, finished_ts) VALUES (?, ?, ?)",
                           (row["kind"], ts - started, ts))
                db.execute("DELETE FROM durations WHERE rowid NOT IN "
                           "(SELECT rowid FROM durations ORDER BY finished_ts DESC LIMIT 200)")
        return True

    def cancel(self, job_id: str, *, owner: str | None = None) -> JobRecord:
        """Queued: cancelled at once. Running: flagged, the worker stops at its next iteration. With ``owner``, only
        that owner's job (another's is :class:`JobNotFound`)."""
        with self._tx() as db:
            row = db.execute("SELECT status FROM jobs WHERE job_id = ? AND (? IS NULL OR owner = ?)",
                             (job_id, owner, owner)).fetchone()
            if row is None:
                raise JobNotFound(job_id)
            status = JobStatus(row[0])
            if status.final:
                raise JobFinished(job_id)
            if status == JobStatus.QUEUED:
                db.execute(
                    "UPDATE jobs SET status = 'cancelled', finished_at = ?, finished_ts = ?, cancel_requested = 1, "
                    "progress = ?, version = version + 1 WHERE job_id = ?",
                    (now_iso(), time.time(), json.dumps(Progress("cancelled").as_dict()), job_id))
            else:
                db.execute("UPDATE jobs SET cancel_requested = 1, version = version + 1 WHERE job_id = ?", (job_id,))
        return self.get(job_id)

    def recover(self, job_id: str, reason: str, max_attempts: int, *, count_attempt: bool = True) -> JobStatus | None:
        """A running job whose worker died: back to queued, or failed once ``max_attempts`` are spent.

        ``count_attempt=False`` (a graceful shutdown interrupted it) gives the attempt back."""
        with self._tx() as db:
            if not count_attempt:
                db.execute("UPDATE jobs SET attempts = MAX(attempts - 1, 0) WHERE job_id = ? AND status = 'running'",
                           (job_id,))
            row = db.execute("SELECT attempts, cancel_requested FROM jobs WHERE job_id = ? AND status = 'running'",
                             (job_id,)).fetchone()
            if row is None:
                return None
            if row["cancel_requested"]:
                new = JobStatus.CANCELLED
                error = None
            elif row["attempts"] >= max_attempts:
                new = JobStatus.FAILED
                error = {"code": "worker_died", "message": f"{reason}; gave up after {row['attempts']} attempts"}
            else:
                new = JobStatus.QUEUED
                error = None
            final = new != JobStatus.QUEUED
            db.execute(
                "UPDATE jobs SET status = ?, worker = NULL, heartbeat = NULL, error = ?, progress = ?, "
                "finished_at = ?, finished_ts = ?, version = version + 1 WHERE job_id = ?",
                (str(new), json.dumps(error) if error else None,
                 json.dumps(Progress(str(new) if final else "requeued").as_dict()),
                 now_iso() if final else None, time.time() if final else None, job_id),
            )
        return new

    def expire(self, ttl_s: float) -> int:
        """Delete final jobs finished more than ``ttl_s`` seconds ago; returns how many."""
        with self._tx() as db:
            cur = db.execute("DELETE FROM jobs WHERE finished_ts IS NOT NULL AND finished_ts < ?",
                             (time.time() - ttl_s,))
        return cur.rowcount

    def close(self) -> None:
        db = getattr(self._local, "db", None)
        if db is not None:
            db.close()
            self._local.db = None


def as_json(value: Any) -> Any:
    """Round-trip through JSON, so what a handler returns is what the store will give back."""
    return json.loads(json.dumps(value))
