"""The Celery queue across hosts: Redis, two API replicas and two workers, each a host of its own (a network
namespace with its own address and host name, on a bridge), the test talking to them over that network.

Jobs submitted to one replica are read, followed (server-sent events) and cancelled through the other; both
worker hosts run jobs; a worker host that vanishes mid-job (all its processes SIGKILLed; another host cannot test
its pids) has the job finished by the other host."""

from __future__ import annotations

import json
import sys
import time

import httpx
import pytest

from service.jobs.redis_store import RedisJobStore
from tests.helpers.celery_workers import CeleryWorker
from tests.helpers.infra import require_netns
from tests.helpers.netns import Lan
from tests.helpers.processes import ServiceProcess
from tests.helpers.redis_server import RedisServer

pytestmark = pytest.mark.e2e

FAST = {"GRASP_JOB_HEARTBEAT_TIMEOUT_S": "3", "GRASP_JOB_VISIBILITY_TIMEOUT_S": "6"}


@pytest.fixture(scope="module")
def hosts(tmp_path_factory):
    require_netns()
    folder = tmp_path_factory.mktemp("hosts")
    with Lan() as lan:
        redis_host, api1, api2, w1, w2 = (lan.add(n) for n in ("redis", "api1", "api2", "worker1", "worker2"))
        started = []
        try:
            redis = RedisServer(folder / "redis", port=6379, host=redis_host.address,
                                prefix=redis_host.prefix()).start()
            started.append(redis)
            url = redis.url()
            workers = {h.name: CeleryWorker(folder, url, env=FAST, prefix=h.prefix(), name=h.name).start()
                       for h in (w1, w2)}
            started += workers.values()
            env = {"GRASP_QUEUE": "celery", "GRASP_REDIS_URL": url, **FAST}
            apis = [ServiceProcess(folder / h.name, host=h.address, port=8000, env=env,
                                   command=[*h.prefix(), sys.executable, "-m", "tests.helpers.jobs_app"]).start()
                    for h in (api1, api2)]
            started += apis
            yield {"redis": redis, "url": url, "apis": apis, "workers": workers}
        finally:
            for process in reversed(started):
                process.stop()


def wait_final(base: str, job_id: str, timeout: float = 90.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = httpx.get(f"{base}/v1/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish")


def test_jobs_submitted_to_one_replica_are_read_from_the_other_and_run_on_both_worker_hosts(hosts):
    one, other = (a.base_url for a in hosts["apis"])
    assert one != other and one.startswith("http://198.18.")
    ids = [httpx.post(f"{one}/v1/test-jobs/count", json={"n": 10, "sleep": 0.1}).json()["job_id"] for _ in range(6)]
    events = []
    with httpx.stream("GET", f"{other}/v1/jobs/{ids[0]}/events", timeout=60) as r:
        assert r.status_code == 200
        for line in r.iter_lines():
            if line.startswith("data:"):
                events.append(json.loads(line.split(":", 1)[1]))
    assert events[-1]["status"] == "succeeded" and any(e["status"] == "running" for e in events)
    jobs = [wait_final(other, job_id) for job_id in ids]
    assert {j["status"] for j in jobs} == {"succeeded"}
    assert {j["result"]["host"] for j in jobs} == {"worker1", "worker2"}  # both machines served the queue
    listed = {j["job_id"] for j in httpx.get(f"{other}/v1/jobs?limit=20").json()["jobs"]}
    assert set(ids) <= listed
    long = httpx.post(f"{other}/v1/test-jobs/count", json={"n": 3000, "sleep": 0.01}).json()["job_id"]
    while httpx.get(f"{one}/v1/jobs/{long}").json()["status"] != "running":
        time.sleep(0.05)
    assert httpx.delete(f"{one}/v1/jobs/{long}").status_code == 200
    assert wait_final(other, long, timeout=15)["status"] == "cancelled"


def test_a_worker_host_that_vanishes_mid_job_has_its_job_finished_by_the_other(hosts):
    one, other = (a.base_url for a in hosts["apis"])
    job_id = httpx.post(f"{one}/v1/test-jobs/count", json={"n": 40, "sleep": 0.1}).json()["job_id"]
    while httpx.get(f"{one}/v1/jobs/{job_id}").json()["progress"]["iteration"] < 3:
        time.sleep(0.05)
    store = RedisJobStore(hosts["url"])
    _, holder_host, _ = store.holder(job_id)
    store.close()
    name = holder_host.split("/")[0]
    hosts["workers"][name].kill()  # every process of that host at once
    done = wait_final(other, job_id)
    assert done["status"] == "succeeded" and done["attempts"] == 2
    assert done["result"]["host"] != name
    hosts["workers"][name].start()
