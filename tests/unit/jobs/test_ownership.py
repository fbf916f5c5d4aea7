"""Job ownership in the store: each owner sees only its jobs, Idempotency-Keys per owner, the per-owner cap counted
in the insert's transaction, and a file written before owners existed opened and migrated in place."""

from __future__ import annotations

import json
import sqlite3

import pytest

from service.jobs.backend import IdempotencyConflict, JobNotFound, QuotaExceeded
from service.jobs.states import JobStatus
from service.jobs.store import JobStore

# The jobs table as the first schema wrote it (before owners), with its file-wide UNIQUE Idempotency-Key.
V1_TABLE = """
CREATE TABLE jobs (job_id TEXT PRIMARY KEY, kind TEXT NOT NULL, status TEXT NOT NULL, request TEXT NOT NULL,
    request_hash TEXT NOT NULL, idempotency_key TEXT UNIQUE, progress TEXT NOT NULL, result TEXT, error TEXT,
    attempts INTEGER NOT NULL DEFAULT 0, cancel_requested INTEGER NOT NULL DEFAULT 0, worker TEXT, heartbeat REAL,
    created_at TEXT NOT NULL, started_at TEXT, finished_at TEXT, finished_ts REAL, version INTEGER NOT NULL DEFAULT 0,
    seq INTEGER);
CREATE INDEX jobs_by_status ON jobs (status, seq);
"""


def test_owners_see_only_their_jobs(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3")
    a, _ = store.submit("count", {"n": 1}, owner="alice")
    b, _ = store.submit("count", {"n": 2}, owner="bob")
    anon, _ = store.submit("count", {"n": 3})
    assert (a.owner, b.owner, anon.owner) == ("alice", "bob", "")
    assert store.get(a.job_id, owner="alice").request == {"n": 1}
    for call in (store.get, store.version, store.cancel):
        with pytest.raises(JobNotFound):
            call(a.job_id, owner="bob")
    assert [j.job_id for j in store.list(owner="bob")] == [b.job_id]
    assert [j.job_id for j in store.list(owner="alice", status=JobStatus.QUEUED)] == [a.job_id]
    assert [j.job_id for j in store.list()] == [anon.job_id, b.job_id, a.job_id]  # owner=None: keys off, every job
    assert store.get(a.job_id).status == JobStatus.QUEUED


def test_idempotency_keys_and_the_cap_are_per_owner(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3")
    a, _ = store.submit("count", {"n": 1}, idempotency_key="k", owner="alice")
    b, created = store.submit("count", {"n": 2}, idempotency_key="k", owner="bob")
    assert created and b.job_id != a.job_id
    again, created = store.submit("count", {"n": 1}, idempotency_key="k", owner="alice")
    assert not created and again.job_id == a.job_id
    with pytest.raises(IdempotencyConflict):
        store.submit("count", {"n": 9}, idempotency_key="k", owner="bob")
    with pytest.raises(QuotaExceeded) as over:
        store.submit("count", {"n": 3}, owner="alice", max_owner_active=1)
    assert (over.value.active, over.value.limit) == (1, 1)
    store.submit("count", {"n": 3}, owner="carol", max_owner_active=1)  # another owner is not held back
    store.submit("count", {"n": 4}, max_owner_active=1)  # nor are jobs without an owner (keys off)
    store.submit("count", {"n": 5}, max_owner_active=1)
    store.cancel(a.job_id)
    store.submit("count", {"n": 6}, owner="alice", max_owner_active=1)


def test_a_file_from_before_owners_is_migrated_on_open(tmp_path):
    path = tmp_path / "jobs.sqlite3"
    db = sqlite3.connect(path)
    db.executescript(V1_TABLE)
    progress = json.dumps({"stage": "queued", "iteration": 0, "total": 0, "fraction": 0.0})
    db.execute("INSERT INTO jobs (job_id, kind, status, request, request_hash, idempotency_key, progress, created_at, "
               "seq) VALUES ('old', 'count', 'queued', ?, 'h', 'k', ?, '2026-01-01T00:00:00.000Z', 1)",
               (json.dumps({"n": 1}), progress))
    db.commit()
    db.close()
    store = JobStore(path)
    old = store.get("old")
    assert old.request == {"n": 1} and old.owner == "" and old.status == JobStatus.QUEUED
    assert [j.job_id for j in store.list(owner="")] == ["old"]
    mine, created = store.submit("count", {"n": 2}, idempotency_key="k", owner="alice")  # the old UNIQUE is gone
    assert created and mine.job_id != "old"
    assert JobStore(path).get("old").owner == ""  # a second open finds it migrated


def test_requests_are_kept_apart_from_the_rows_progress_rewrites(tmp_path):
    """A job's row is rewritten on every progress write, so its request (a whole-body request holds its meshes)
    lives in a table of its own; reads, claims and idempotent replays still return it whole."""
    path = tmp_path / "jobs.sqlite3"
    store = JobStore(path)
    big = {"mesh": "x" * 200_000}
    job, _ = store.submit("count", big, idempotency_key="k")
    db = sqlite3.connect(path)
    assert db.execute("SELECT length(request) FROM jobs WHERE job_id = ?", (job.job_id,)).fetchone() == (0,)
    assert db.execute("SELECT length(request) FROM requests WHERE job_id = ?", (job.job_id,)).fetchone()[0] > 200_000
    assert store.get(job.job_id).request == big and store.get(job.job_id, with_request=False).request == {}
    assert store.submit("count", big, idempotency_key="k")[0].request == big
    claimed = store.claim("w1")
    assert claimed.job_id == job.job_id and claimed.request == big
