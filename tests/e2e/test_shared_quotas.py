"""Per-key quotas with the distributed backend are one budget for all API replicas: two real `grasp-service serve`
processes on one real redis-server (GRASP_QUEUE=celery, keys on, no worker, so jobs stay queued); a key's request
rate spent on one replica is spent on the other, and so is its cap on queued and running jobs."""

from __future__ import annotations

import json

import httpx
import pytest

from service.api.auth import new_key
from tests.helpers.paths import ROOT
from tests.helpers.processes import ServiceProcess

pytestmark = pytest.mark.e2e

ALICE, BOB, CAROL = new_key(), new_key(), new_key()
KEYS = f"alice:{ALICE},bob:{BOB},carol:{CAROL}"
GRASP = json.loads((ROOT / "openapi/examples/grasp_cup.json").read_text())
RATE_PER_MIN = 20  # one token every 3 s: the test spends a budget far faster than it refills


def as_(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture(scope="module")
def replicas(tmp_path_factory, redis_server):
    folder = tmp_path_factory.mktemp("shared-quotas")
    env = {"GRASP_QUEUE": "celery", "GRASP_REDIS_URL": redis_server.fresh_url(), "GRASP_API_KEYS": KEYS,
           "GRASP_MAX_JOBS_PER_KEY": "2", "GRASP_RATE_LIMIT_PER_MIN": str(RATE_PER_MIN)}
    with ServiceProcess(folder / "a", env=env) as a, ServiceProcess(folder / "b", env=env) as b, \
            httpx.Client(base_url=a.base_url, timeout=60) as first, \
            httpx.Client(base_url=b.base_url, timeout=60) as second:
        yield first, second


def test_a_keys_request_rate_spent_on_one_replica_is_spent_on_the_other(replicas):
    first, second = replicas
    answers = [first.get("/v1/jobs", headers=as_(ALICE)) for _ in range(RATE_PER_MIN)]
    assert [r.status_code for r in answers] == [200] * RATE_PER_MIN
    assert answers[0].headers["ratelimit-remaining"] == str(RATE_PER_MIN - 1)
    assert answers[-1].headers["ratelimit-remaining"] == "0"
    limited = second.get("/v1/jobs", headers=as_(ALICE))
    assert limited.status_code == 429 and limited.json()["error"]["code"] == "rate_limited"
    assert 1 <= int(limited.headers["retry-after"]) <= 3
    assert limited.headers["ratelimit-limit"] == str(RATE_PER_MIN)
    assert first.get("/v1/jobs", headers=as_(ALICE)).status_code == 429  # the first replica agrees
    assert second.get("/v1/jobs", headers=as_(CAROL)).status_code == 200  # another key is not held back


def test_a_keys_job_cap_filled_on_one_replica_holds_on_the_other(replicas):
    first, second = replicas
    ids = []
    for seed in (1, 2):
        r = first.post("/v1/grasp-jobs", json={**GRASP, "seed": seed}, headers=as_(BOB))
        assert r.status_code == 202, r.text
        ids.append(r.json()["job_id"])
    r = second.post("/v1/grasp-jobs", json={**GRASP, "seed": 3}, headers=as_(BOB))
    assert r.status_code == 429 and r.json()["error"]["code"] == "quota_exceeded", r.text
    assert r.json()["error"]["details"]["active"] == 2 and int(r.headers["retry-after"]) >= 1
    assert second.post("/v1/grasp-jobs", json={**GRASP, "seed": 3}, headers=as_(CAROL)).status_code == 202
    assert second.delete(f"/v1/jobs/{ids[0]}", headers=as_(BOB)).json()["status"] == "cancelled"
    assert second.post("/v1/grasp-jobs", json={**GRASP, "seed": 3}, headers=as_(BOB)).status_code == 202
    assert first.post("/v1/grasp-jobs", json={**GRASP, "seed": 4}, headers=as_(BOB)).status_code == 429
