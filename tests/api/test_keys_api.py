"""API keys over HTTP (in-process): 401s, the two ways to send a key, open health routes, /metrics, job ownership,
Idempotency-Keys per key and job quotas (on both job backends), the per-key rate (an injected clock), the synchronous
compute cap."""

from __future__ import annotations

import json
import logging

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.api.auth import ApiKeys, KeyFileError, digest, file_line, new_key, parse_key_file
from service.api.quotas import TokenBuckets
from service.api.shared_quotas import RedisTokenBuckets
from service.settings import Settings
from tests.helpers.clients import error, make_client
from tests.helpers.jobs_app import make_app
from tests.helpers.processes import free_port

ALICE, BOB = "gsk_alice-test-key", "gsk_bob-test-key"
KEYS = f"alice:{ALICE},bob:{BOB}"


def as_(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture(scope="module")
def keyed(bundle):
    with make_client(bundle=bundle, api_keys=KEYS) as c:
        yield c


@pytest.fixture(params=["embedded", "celery"])
def jobs_client(request, tmp_path, bundle):
    """The queue's test job kinds behind keys, on both backends (Celery: a real Redis, its rate limits there too);
    no worker, so jobs stay queued."""
    settings = Settings(data_dir=tmp_path, workers=0, api_keys=KEYS, max_jobs_per_key=2, queue_limit=10)
    if request.param == "celery":
        settings = settings.model_copy(update={"queue": "celery",
                                               "redis_url": request.getfixturevalue("redis_server").fresh_url()})
    with TestClient(make_app(settings, bundle=bundle)) as c:
        yield c


def test_no_key_and_an_unknown_key_are_401_with_a_challenge(keyed):
    r = keyed.get("/v1/models")
    err = error(r, 401, "unauthenticated")
    assert r.headers["www-authenticate"] == 'Bearer realm="grasp-service"' and "X-API-Key" in err["message"]
    r = keyed.get("/v1/models", headers=as_("gsk_not-a-key"))
    error(r, 401, "unauthenticated")
    assert r.headers["www-authenticate"] == 'Bearer realm="grasp-service", error="invalid_token"'
    error(keyed.get("/v1/models", headers={"Authorization": f"Basic {ALICE}"}), 401, "unauthenticated")
    error(keyed.post("/v1/reaching-field", json={}), 401, "unauthenticated")  # before the body is looked at
    error(keyed.get("/models"), 401, "unauthenticated")  # the unversioned aliases too


def test_bearer_and_x_api_key_are_both_accepted(keyed):
    assert keyed.get("/v1/models", headers=as_(ALICE)).status_code == 200
    assert keyed.get("/v1/models", headers={"X-API-Key": BOB}).status_code == 200


def test_health_is_open_and_metrics_need_a_key_unless_public(keyed, bundle):
    assert keyed.get("/healthz").status_code == 200
    assert keyed.get("/readyz").status_code == 200
    assert keyed.get("/docs").status_code == 200 and keyed.get("/openapi.json").status_code == 200
    error(keyed.get("/metrics"), 401, "unauthenticated")
    assert keyed.get("/metrics", headers=as_(ALICE)).status_code == 200
    with make_client(bundle=bundle, api_keys=KEYS, metrics_public=True) as c:
        assert c.get("/metrics").status_code == 200


def test_keys_off_by_default(client):
    assert client.get("/v1/models").status_code == 200
    assert client.get("/v1/models", headers=as_("anything")).status_code == 200


def test_key_file_lines_and_malformed_key_settings(tmp_path):
    key = new_key()
    assert key.startswith("gsk_") and len(key) > 40 and new_key() != key
    path = tmp_path / "keys"
    path.write_text(f"# production keys\n{file_line('carol', key)}\n\n{file_line('dave', 'other')}  # dave's\n")
    keys = ApiKeys.from_settings(Settings(api_keys_file=path, api_keys="erin:e-key"))
    assert keys.identify(key) == "carol" and keys.identify("other") == "dave" and keys.identify("e-key") == "erin"
    assert keys.identify("nope") is None and keys.identify("") is None
    assert key not in path.read_text() and digest(key) in path.read_text()  # only the hash is stored
    for bad in ("alice", "alice:", ":key", "a b:key"):
        with pytest.raises(KeyFileError):
            ApiKeys.from_settings(Settings(api_keys=bad))
    with pytest.raises(KeyFileError):
        ApiKeys.from_settings(Settings(api_keys="a:1,a:2"))
    with pytest.raises(KeyFileError):
        parse_key_file("carol not-a-digest extra\n")
    with pytest.raises(KeyFileError):
        ApiKeys(parse_key_file("carol 1234\n"))


def test_keys_are_never_logged_only_their_names(keyed, caplog):
    with caplog.at_level(logging.INFO, logger="service.access"):
        keyed.get("/v1/models", headers=as_(ALICE))
        keyed.get("/v1/models", headers={"X-API-Key": "gsk_wrong-key"})
    lines = [json.loads(r.getMessage()) for r in caplog.records if r.name == "service.access"]
    assert [(x["route"], x["status"], x["key"]) for x in lines] == [("/v1/models", 200, "alice"),
                                                                   ("/v1/models", 401, None)]
    text = caplog.text
    assert ALICE not in text and "gsk_wrong-key" not in text


def test_a_key_sees_only_its_own_jobs(jobs_client):
    c = jobs_client
    mine = c.post("/v1/test-jobs/count", json={"n": 1}, headers=as_(ALICE)).json()["job_id"]
    theirs = c.post("/v1/test-jobs/count", json={"n": 2}, headers=as_(BOB)).json()["job_id"]
    assert c.get(f"/v1/jobs/{mine}", headers=as_(ALICE)).status_code == 200
    for method, path in (("GET", f"/v1/jobs/{mine}"), ("DELETE", f"/v1/jobs/{mine}"),
                         ("GET", f"/v1/jobs/{mine}/events"), ("GET", f"/v1/jobs/{mine}/scene.glb"),
                         ("GET", f"/v1/jobs/{mine}/preview.png")):
        error(c.request(method, path, headers=as_(BOB)), 404, "job_not_found")  # not 403: nothing is confirmed
    assert [j["job_id"] for j in c.get("/v1/jobs", headers=as_(BOB)).json()["jobs"]] == [theirs]
    assert [j["job_id"] for j in c.get("/v1/jobs", headers=as_(ALICE)).json()["jobs"]] == [mine]
    assert c.get(f"/v1/jobs/{mine}", headers=as_(ALICE)).json()["status"] == "queued"  # bob's DELETE did nothing
    assert c.delete(f"/v1/jobs/{mine}", headers=as_(ALICE)).json()["status"] == "cancelled"


def test_idempotency_keys_are_scoped_per_api_key(jobs_client):
    c = jobs_client
    h = {"Idempotency-Key": "order-1"}
    a = c.post("/v1/test-jobs/count", json={"n": 1}, headers={**h, **as_(ALICE)})
    b = c.post("/v1/test-jobs/count", json={"n": 2}, headers={**h, **as_(BOB)})  # same key, other body: no conflict
    assert a.status_code == b.status_code == 202 and a.json()["job_id"] != b.json()["job_id"]
    again = c.post("/v1/test-jobs/count", json={"n": 1}, headers={**h, **as_(ALICE)})
    assert again.json()["job_id"] == a.json()["job_id"] and again.headers["idempotent-replayed"] == "true"
    error(c.post("/v1/test-jobs/count", json={"n": 3}, headers={**h, **as_(BOB)}), 409, "idempotency_conflict")


def test_a_key_over_its_job_quota_gets_429(jobs_client):
    c = jobs_client
    ids = [c.post("/v1/test-jobs/count", json={"n": i}, headers=as_(ALICE)).json()["job_id"] for i in range(2)]
    r = c.post("/v1/test-jobs/count", json={"n": 9}, headers=as_(ALICE))
    err = error(r, 429, "quota_exceeded")
    assert int(r.headers["retry-after"]) >= 1 and err["details"]["limit"] == 2 and err["details"]["active"] == 2
    assert c.post("/v1/test-jobs/count", json={"n": 9}, headers=as_(BOB)).status_code == 202  # bob has his own
    c.delete(f"/v1/jobs/{ids[0]}", headers=as_(ALICE))  # a cancelled job frees its place
    assert c.post("/v1/test-jobs/count", json={"n": 9}, headers=as_(ALICE)).status_code == 202


def test_the_request_rate_is_a_token_bucket_per_key(bundle, tmp_path):
    clock = FakeClock()
    app_settings = Settings(data_dir=tmp_path, workers=0, api_keys=KEYS)
    with TestClient(create_app(app_settings, bundle=bundle, limiter=TokenBuckets(3, clock=clock))) as c:
        answers = [c.get("/v1/models", headers=as_(ALICE)) for _ in range(3)]
        assert [r.status_code for r in answers] == [200, 200, 200]
        assert [r.headers["ratelimit-remaining"] for r in answers] == ["2", "1", "0"]
        assert answers[0].headers["ratelimit-limit"] == "3" and answers[0].headers["ratelimit-policy"] == "3;w=60"
        r = c.get("/v1/models", headers=as_(ALICE))
        err = error(r, 429, "rate_limited")
        assert r.headers["retry-after"] == "20" and err["details"]["retry_after_s"] == 20  # 3/min: one per 20 s
        assert r.headers["ratelimit-remaining"] == "0" and r.headers["ratelimit-reset"] == "60"
        assert c.get("/v1/models", headers=as_(BOB)).status_code == 200  # bob's budget is his own
        assert c.get("/healthz").status_code == 200  # open routes take nothing
        clock.now += 19.9
        error(c.get("/v1/models", headers=as_(ALICE)), 429, "rate_limited")
        clock.now += 0.2
        assert c.get("/v1/models", headers=as_(ALICE)).status_code == 200
        clock.now += 3600
        assert c.get("/v1/models", headers=as_(ALICE)).headers["ratelimit-remaining"] == "2"  # full, not more


def test_token_buckets_refill_continuously_up_to_the_limit():
    clock = FakeClock()
    buckets = TokenBuckets(60, clock=clock)  # one a second
    assert all(buckets.hit("k").allowed for _ in range(60))
    denied = buckets.hit("k")
    assert not denied.allowed and denied.retry_after_s == 1 and denied.remaining == 0
    clock.now += 2.5
    assert [buckets.hit("k").allowed for _ in range(3)] == [True, True, False]
    with pytest.raises(ValueError):
        TokenBuckets(0)


def test_buckets_in_redis_are_shared_and_fall_back_to_this_process_when_redis_is_away(redis_server):
    url = redis_server.fresh_url()
    one, other = RedisTokenBuckets(url, 3), RedisTokenBuckets(url, 3)  # two API replicas
    assert [one.hit("alice").allowed for _ in range(3)] == [True] * 3
    spent = other.hit("alice")
    assert not spent.allowed and spent.remaining == 0 and 1 <= spent.retry_after_s <= 20
    assert other.hit("bob").allowed
    assert 0 < one.client.ttl("grasp:rate:alice") <= 61  # a bucket left alone goes once it would be full
    away = RedisTokenBuckets(f"redis://127.0.0.1:{free_port()}/0", 2)
    assert [away.hit("alice").allowed for _ in range(3)] == [True, True, False]  # this replica's own buckets
    for b in (one, other, away):
        b.close()


def test_synchronous_requests_over_the_compute_cap_point_to_their_job_route(keyed):
    for path, job_route in (("/v1/grasp", "/v1/grasp-jobs"), ("/v1/reaching-body", "/v1/reaching-body-jobs")):
        body = ({"object": {"mesh": {"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 2]]}}}
                if path == "/v1/grasp" else {"target": [0.4, 0.1, 1.0], "approach_direction": [0.0, -1.0, 0.0]})
        err = error(keyed.post(path, json={**body, "num_samples": 65}, headers=as_(ALICE)), 422,
                    "too_many_sync_samples", "num_samples")
        assert err["details"]["job_route"] == job_route and err["details"]["limit"] == 64
        assert job_route in err["message"]
        error(keyed.post(path, json={**body, "num_samples": 5000}, headers=as_(ALICE)), 422, "too_many_samples",
              "num_samples")
