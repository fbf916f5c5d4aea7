"""The Celery queue's job records on a real Redis, transition by transition: the claim guard (a delivery runs a job
only when it is queued or its worker is gone), outcomes only from the holder, cancellation, owners, the queue limit
across replicas, the sweeper's steps (silent workers, the outbox, pruning) and an unreachable Redis."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from service.jobs.backend import (
    IdempotencyConflict,
    JobFinished,
    JobNotFound,
    Progress,
    QueueFull,
    QueueUnavailable,
    QuotaExceeded,
)
from service.jobs.redis_store import RedisJobStore
from service.jobs.states import JobStatus
from service.usecases.packed_mesh import pack_mesh, unpack_mesh
from tests.helpers.processes import free_port

TTL = 3600.0


@pytest.fixture
def store(redis_server):
    s = RedisJobStore(redis_server.fresh_url())
    s.client.flushdb()
    yield s
    s.close()


def submit(store: RedisJobStore, request: dict | None = None, **kwargs):
    return store.submit("count", request or {"n": 1}, max_depth=kwargs.pop("max_depth", 100),
                        outbox_due_ms=kwargs.pop("outbox_due_ms", 0), **kwargs)


def claim(store: RedisJobStore, job_id: str, worker: str = "w1", **kwargs):
    return store.claim(job_id, worker, "host-a", 4242, stale_after_s=kwargs.pop("stale_after_s", 30.0),
                       max_attempts=kwargs.pop("max_attempts", 3), ttl_s=TTL, **kwargs)


def test_a_job_goes_queued_running_succeeded_and_its_result_is_stored_once(store):
    job, created = submit(store, {"n": 3})
    assert created and job.status == JobStatus.QUEUED and job.request == {"n": 3} and job.attempts == 0
    assert claim(store, job.job_id) == ("claimed", 1)
    owned, cancel = store.progress(job.job_id, "w1", Progress("counting", 1, 3, 1 / 3))
    assert owned and not cancel
    running = store.get(job.job_id)
    assert running.status == JobStatus.RUNNING and running.progress.iteration == 1 and running.version >= 2
    assert store.finish(job.job_id, "w1", JobStatus.SUCCEEDED, result={"big": list(range(1000))},
                        progress=Progress("done", 3, 3, 1.0), ttl_s=TTL)
    done = store.get(job.job_id)
    assert done.status == JobStatus.SUCCEEDED and done.result == {"big": list(range(1000))}
    assert done.finished_at and done.progress.fraction == 1.0
    job_hash = store.client.hgetall(f"grasp:job:{job.job_id}")
    assert b"result" not in job_hash  # the result lives in its own key, once
    assert 0 < store.client.ttl(f"grasp:result:{job.job_id}") <= TTL + 300
    assert store.median_duration("count") is not None
    assert store.counts() == {"queued": 0, "running": 0, "succeeded": 1, "failed": 0, "cancelled": 0}


def test_the_claim_guard(store):
    job, _ = submit(store)
    assert claim(store, job.job_id) == ("claimed", 1)
    assert claim(store, job.job_id, "w2") == ("busy", 0)  # a live worker holds it: a duplicate delivery waits
    assert not store.finish(job.job_id, "w2", JobStatus.SUCCEEDED, result=1, progress=Progress(), ttl_s=TTL)
    # its holder is known dead (same host, pid gone): taken over at once, the attempt counted
    assert claim(store, job.job_id, "w2", dead_holder="w1") == ("claimed", 2)
    assert store.progress(job.job_id, "w1", None) == (False, False)  # the old holder learns it lost the job
    assert not store.finish(job.job_id, "w1", JobStatus.SUCCEEDED, result=1, progress=Progress(), ttl_s=TTL)
    time.sleep(0.05)
    # silent past the heartbeat timeout: taken over; then the last attempt's worker dies too
    assert claim(store, job.job_id, "w3", stale_after_s=0.01) == ("claimed", 3)
    assert claim(store, job.job_id, "w4", dead_holder="w3") == ("final", 0)
    failed = store.get(job.job_id)
    assert failed.status == JobStatus.FAILED and failed.attempts == 3
    assert failed.error["code"] == "worker_died" and "w3 died; gave up after 3 attempts" in failed.error["message"]
    assert claim(store, job.job_id, "w5") == ("final", 0)  # a late duplicate of a finished job does nothing
    assert claim(store, "no-such-job") == ("missing", 0)


def test_a_job_keeps_the_attempts_bound_it_was_submitted_with(store):
    job, _ = submit(store, max_attempts=1)
    claim(store, job.job_id, max_attempts=5)  # a worker configured otherwise
    assert claim(store, job.job_id, "w2", dead_holder="w1", max_attempts=5) == ("final", 0)
    assert store.get(job.job_id).error["message"].endswith("gave up after 1 attempts")


def test_cancel_queued_running_final_and_unknown(store):
    queued, _ = submit(store)
    assert store.cancel(queued.job_id, ttl_s=TTL).status == JobStatus.CANCELLED
    assert claim(store, queued.job_id) == ("final", 0)  # its message, delivered later, runs nothing
    running, _ = submit(store)
    claim(store, running.job_id)
    assert store.cancel(running.job_id, ttl_s=TTL).status == JobStatus.RUNNING
    assert store.progress(running.job_id, "w1", None) == (True, True)  # the worker sees it at its next write
    assert store.finish(running.job_id, "w1", JobStatus.CANCELLED, progress=Progress("cancelled"), ttl_s=TTL)
    with pytest.raises(JobFinished):
        store.cancel(running.job_id, ttl_s=TTL)
    with pytest.raises(JobNotFound):
        store.cancel("no-such-job", ttl_s=TTL)


def test_a_stored_request_with_packed_meshes_comes_back_as_stored_and_keys_replays_by_content(store):
    v, f = np.random.default_rng(1).standard_normal((300, 3)), np.arange(900).reshape(300, 3) % 300
    request = {"receptacle": {"mesh": pack_mesh(v, f)}, "hand": "right", "stored_format": 2}
    job, _ = submit(store, request, idempotency_key="scene-1")
    back = store.get(job.job_id).request
    assert back == request and np.array_equal(unpack_mesh(back["receptacle"]["mesh"])[0], v)
    poll = store.get(job.job_id, with_request=False)  # what the API's polls read: all but the request
    assert poll.request == {} and poll == dataclasses.replace(store.get(job.job_id), request={})
    same = {"stored_format": 2, "hand": "right", "receptacle": {"mesh": pack_mesh(v.copy(), f.copy())}}
    assert submit(store, same, idempotency_key="scene-1") == (store.get(job.job_id), False)
    v[0, 0] += 1e-12
    with pytest.raises(IdempotencyConflict):
        submit(store, {**request, "receptacle": {"mesh": pack_mesh(v, f)}}, idempotency_key="scene-1")


def test_owners_see_their_own_jobs_and_idempotency_keys_are_per_owner(store):
    a, _ = submit(store, {"n": 1}, owner="alice", idempotency_key="k")
    b, created = submit(store, {"n": 2}, owner="bob", idempotency_key="k")
    assert created and b.job_id != a.job_id and b.owner == "bob"
    again, created = submit(store, {"n": 1}, owner="alice", idempotency_key="k")
    assert not created and again.job_id == a.job_id
    with pytest.raises(IdempotencyConflict):
        submit(store, {"n": 3}, owner="alice", idempotency_key="k")
    with pytest.raises(JobNotFound):
        store.get(a.job_id, owner="bob")
    with pytest.raises(JobNotFound):
        store.cancel(a.job_id, owner="bob", ttl_s=TTL)
    assert [j.job_id for j in store.list(owner="alice")] == [a.job_id]
    assert [j.job_id for j in store.list()] == [b.job_id, a.job_id]  # no owner: every job (keys off)


def test_the_queue_limit_holds_across_replicas(store):
    other = RedisJobStore(store.url)  # another API replica
    submit(store, max_depth=2)
    running, _ = submit(other, max_depth=2)
    claim(store, running.job_id)  # running counts as well as queued
    with pytest.raises(QueueFull) as full:
        submit(other, max_depth=2)
    assert full.value.depth == 2
    other.close()


def test_a_keys_cap_on_queued_and_running_jobs_holds_across_replicas(store):
    other = RedisJobStore(store.url)  # another API replica
    cap = {"owner": "alice", "max_owner_active": 2}
    first, _ = submit(store, {"n": 1}, idempotency_key="k", **cap)
    second, _ = submit(other, {"n": 2}, **cap)
    claim(store, second.job_id)  # running counts as well as queued
    with pytest.raises(QuotaExceeded) as over:
        submit(other, {"n": 3}, **cap)
    assert over.value.active == 2 and over.value.limit == 2
    again, created = submit(other, {"n": 1}, idempotency_key="k", **cap)  # a replay is not a new job
    assert not created and again.job_id == first.job_id
    submit(other, {"n": 3}, owner="bob", max_owner_active=2)  # bob has his own
    submit(other, {"n": 3}, **{**cap, "owner": None})  # keys off: no owner, no cap
    store.finish(second.job_id, "w1", JobStatus.SUCCEEDED, result={}, progress=Progress(), ttl_s=TTL)
    submit(other, {"n": 3}, **cap)  # a finished job frees its place
    with pytest.raises(QuotaExceeded):
        submit(store, {"n": 4}, **cap)
    store.cancel(first.job_id, ttl_s=TTL)  # and so does a cancelled one
    submit(store, {"n": 4}, **cap)
    assert store.client.scard("grasp:active:alice") == 2  # trimmed at each submission: bounded by the cap
    other.close()


def test_sweeper_steps_silent_workers_outbox_and_pruning(store):
    keys_before = set(store.scan_keys())
    stale, _ = submit(store, {"n": 1})
    flagged, _ = submit(store, {"n": 2})
    spent, _ = submit(store, {"n": 3})
    for job in (stale, flagged, spent):
        claim(store, job.job_id)
    store.cancel(flagged.job_id, ttl_s=TTL)
    store.client.hset(f"grasp:job:{spent.job_id}", "attempts", 3)
    for job in (stale, flagged, spent):  # forget the outbox entries the submissions made
        store.client.zrem("grasp:outbox", job.job_id)
    time.sleep(0.05)
    recovered = dict(store.recover(stale_after_s=0.01, max_attempts=3, ttl_s=TTL))
    assert recovered == {stale.job_id: "queued", flagged.job_id: "cancelled", spent.job_id: "failed"}
    requeued = store.get(stale.job_id)
    assert requeued.status == JobStatus.QUEUED and requeued.progress.stage == "requeued"
    assert store.get(spent.job_id).error["code"] == "worker_died"
    # the re-queued job needs a message: it is in the outbox, leased to one sweeper at a time
    taken = store.take_outbox(lease_s=30.0)
    assert [job_id for job_id, _ in taken] == [stale.job_id]
    assert store.take_outbox(lease_s=30.0) == []
    store.ack_outbox(*taken[0])
    assert store.client.zcard("grasp:outbox") == 0
    # finished jobs go at their TTL with their result, Idempotency-Key and index entries
    claim(store, stale.job_id)
    store.finish(stale.job_id, "w1", JobStatus.SUCCEEDED, result={"x": 1}, progress=Progress(), ttl_s=TTL)
    keyed, _ = submit(store, {"n": 4}, idempotency_key="key")
    store.cancel(keyed.job_id, ttl_s=TTL)
    assert store.prune(TTL) == 0
    time.sleep(0.05)
    assert store.prune(0.01) == 4
    with pytest.raises(JobNotFound):
        store.get(stale.job_id)
    assert store.list() == []
    left = set(store.scan_keys()) - keys_before
    assert left <= {"grasp:seq", "grasp:durations:count"}, left


def test_a_listing_skips_records_that_expired_before_the_sweeper_came(store):
    a, _ = submit(store, {"n": 1})
    b, _ = submit(store, {"n": 2})
    store.client.delete(f"grasp:job:{a.job_id}")  # as its EXPIRE would
    assert [j.job_id for j in store.list()] == [b.job_id]
    assert store.client.zcard("grasp:index") == 1


def test_an_unreachable_redis_is_queue_unavailable_at_once():
    store = RedisJobStore(f"redis://127.0.0.1:{free_port()}/0")
    t = time.monotonic()
    assert not store.ping()
    for call in (lambda: store.get("x"), lambda: submit(store), lambda: store.list(), lambda: store.counts()):
        with pytest.raises(QueueUnavailable):
            call()
    assert time.monotonic() - t < 5.0
