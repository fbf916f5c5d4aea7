"""API keys against real `grasp-service serve` processes: 401s, one key cannot see, read, cancel or list another's
jobs, the rate and job quotas answer 429 with Retry-After, a slow body is cut off, every response has a request id
and every request one access line without the key; and the job routes of the synchronous endpoints run the same
use cases as the endpoints themselves."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from service.api.auth import new_key
from tests.helpers.paths import ROOT
from tests.helpers.processes import ServiceProcess

pytestmark = pytest.mark.e2e

ALICE, BOB, CAROL = new_key(), new_key(), new_key()
KEYS = f"alice:{ALICE},bob:{BOB},carol:{CAROL}"
GRASP = json.loads((ROOT / "openapi/examples/grasp_cup.json").read_text())
REACH = json.loads((ROOT / "openapi/examples/reaching_body.json").read_text())
RATE_PER_MIN = 30


def as_(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    """Keys on, no worker (jobs stay queued), two jobs a key, 30 requests a minute, a 1 s body timeout."""
    env = {"GRASP_API_KEYS": KEYS, "GRASP_WORKERS": "0", "GRASP_MAX_JOBS_PER_KEY": "2",
           "GRASP_RATE_LIMIT_PER_MIN": str(RATE_PER_MIN), "GRASP_BODY_TIMEOUT_S": "1", "GRASP_LOG_LEVEL": "info"}
    with ServiceProcess(tmp_path_factory.mktemp("keys-e2e"), env=env) as s:
        yield s


@pytest.fixture(scope="module")
def http(keyed):
    with httpx.Client(base_url=keyed.base_url, timeout=60) as c:
        yield c


def test_no_key_or_a_wrong_key_is_401(http):
    for headers in ({}, as_("gsk_wrong"), {"X-API-Key": "gsk_wrong"}):
        r = http.get("/v1/jobs", headers=headers)
        assert r.status_code == 401 and r.json()["error"]["code"] == "unauthenticated"
        assert r.headers["www-authenticate"].startswith('Bearer realm="grasp-service"')
    assert http.post("/v1/grasp", json=GRASP).status_code == 401
    assert http.get("/healthz").status_code == 200 and http.get("/readyz").status_code == 200


def test_a_key_cannot_see_read_cancel_or_list_another_keys_jobs(http):
    r = http.post("/v1/grasp-jobs", json=GRASP, headers=as_(ALICE))
    assert r.status_code == 202, r.text
    job = r.json()["job_id"]
    assert http.get(f"/v1/jobs/{job}", headers=as_(ALICE)).json()["status"] == "queued"
    for method, path in (("GET", f"/v1/jobs/{job}"), ("GET", f"/v1/jobs/{job}/events"), ("DELETE", f"/v1/jobs/{job}"),
                         ("GET", f"/v1/jobs/{job}/scene.glb")):
        r = http.request(method, path, headers=as_(BOB))
        assert r.status_code == 404 and r.json()["error"]["code"] == "job_not_found", (method, path, r.text)
    assert job not in [j["job_id"] for j in http.get("/v1/jobs", headers=as_(BOB)).json()["jobs"]]
    assert job in [j["job_id"] for j in http.get("/v1/jobs", headers=as_(ALICE)).json()["jobs"]]
    assert http.get(f"/v1/jobs/{job}", headers=as_(ALICE)).json()["status"] == "queued"  # bob's DELETE did nothing
    assert http.delete(f"/v1/jobs/{job}", headers=as_(ALICE)).json()["status"] == "cancelled"


def test_the_job_quota_is_429_with_retry_after(http):
    ids = []
    for seed in (1, 2):
        r = http.post("/v1/grasp-jobs", json={**GRASP, "seed": seed}, headers=as_(BOB))
        assert r.status_code == 202, r.text
        ids.append(r.json()["job_id"])
    r = http.post("/v1/grasp-jobs", json={**GRASP, "seed": 3}, headers=as_(BOB))
    assert r.status_code == 429 and r.json()["error"]["code"] == "quota_exceeded"
    assert int(r.headers["retry-after"]) >= 1
    for job in ids:
        http.delete(f"/v1/jobs/{job}", headers=as_(BOB))
    assert http.post("/v1/grasp-jobs", json={**GRASP, "seed": 3}, headers=as_(BOB)).status_code == 202


def test_the_request_rate_is_429_with_retry_after_and_ratelimit_headers(http):
    """Carol's own budget (30 a minute, refilled at one per 2 s): a 429 comes long before 200 quick requests."""
    answers = []
    for _ in range(200):
        answers.append(http.get("/v1/jobs", headers=as_(CAROL)))
        if answers[-1].status_code == 429:
            break
    limited = answers[-1]
    assert limited.status_code == 429 and limited.json()["error"]["code"] == "rate_limited"
    assert len(answers) > RATE_PER_MIN
    assert 1 <= int(limited.headers["retry-after"]) <= 2
    assert limited.headers["ratelimit-limit"] == str(RATE_PER_MIN) and limited.headers["ratelimit-remaining"] == "0"
    assert answers[0].headers["ratelimit-remaining"] == str(RATE_PER_MIN - 1)
    assert http.get("/v1/jobs", headers=as_(ALICE)).status_code == 200  # another key is not held back


def test_a_slow_body_is_cut_off(keyed):
    with socket.create_connection(("127.0.0.1", keyed.port), timeout=20) as s:
        s.sendall(b"POST /v1/reaching-field HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                  b"Authorization: Bearer " + ALICE.encode() + b"\r\nContent-Length: 100000\r\n\r\n{\"object\": ")
        start = time.monotonic()
        received = b""
        while b"\r\n\r\n" not in received or not received.rstrip().endswith(b"}"):
            chunk = s.recv(65536)
            if not chunk:
                break
            received += chunk
        waited = time.monotonic() - start
        assert received.startswith(b"HTTP/1.1 408"), received[:200]
        assert b"request_timeout" in received and waited < 15
        s.settimeout(10)
        assert s.recv(1) == b""  # and the server closed the connection


def test_request_ids_and_one_access_line_per_request_without_the_key(http, keyed):
    r = http.get("/v1/jobs", headers={**as_(ALICE), "X-Request-ID": "e2e-trace-1"})
    assert r.headers["x-request-id"] == "e2e-trace-1"
    assert len(http.get("/v1/nowhere", headers=as_(ALICE)).headers["x-request-id"]) == 32
    deadline = time.monotonic() + 10
    while '"e2e-trace-1"' not in keyed.log() and time.monotonic() < deadline:
        time.sleep(0.1)
    lines = [json.loads(line) for line in keyed.log().splitlines() if line.startswith('{"method"')]
    mine = [x for x in lines if x["request_id"] == "e2e-trace-1"]
    assert mine == [{"method": "GET", "route": "/v1/jobs", "status": 200, "ms": mine[0]["ms"], "key": "alice",
                     "request_id": "e2e-trace-1"}]
    assert any(x["status"] == 401 and x["key"] is None for x in lines)
    log = keyed.log()
    assert ALICE not in log and BOB not in log and CAROL not in log


@pytest.fixture(scope="module")
def worker_service(tmp_path_factory):
    env = {"GRASP_API_KEYS": KEYS, "GRASP_WORKERS": "1"}
    with ServiceProcess(tmp_path_factory.mktemp("keys-jobs-e2e"), env=env) as s:
        yield s


def wait_final(c: httpx.Client, job: str, key: str, timeout_s: float = 180.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        out = c.get(f"/v1/jobs/{job}", headers=as_(key)).json()
        if out["status"] in ("succeeded", "failed", "cancelled"):
            return out
        time.sleep(0.2)
    raise AssertionError(f"job {job} did not finish in {timeout_s:.0f} s")


def test_grasp_and_reaching_body_jobs_answer_what_the_synchronous_routes_answer(worker_service):
    with httpx.Client(base_url=worker_service.base_url, timeout=120) as c:
        for sync, jobs, body, items in (("/v1/grasp", "/v1/grasp-jobs", GRASP, "grasps"),
                                        ("/v1/reaching-body", "/v1/reaching-body-jobs", REACH, "bodies")):
            r = c.post(jobs, json=body, headers=as_(ALICE))
            assert r.status_code == 202 and r.headers["location"] == r.json()["links"]["self"], r.text
            job = wait_final(c, r.json()["job_id"], ALICE)
            assert job["status"] == "succeeded", job["error"]
            direct = c.post(sync, json=body, headers=as_(ALICE)).json()
            assert job["result"][items] == direct[items]  # same request, same seed: the same figures
            assert c.get(f"/v1/jobs/{job['job_id']}", headers=as_(BOB)).status_code == 404


def readme_key_commands() -> tuple[str, str]:
    """The README's `keys new` and keyed curl lines (Run, API keys)."""
    lines = (ROOT / "README.md").read_text().splitlines()
    new = next(ln for ln in lines if ln.startswith("grasp-service keys new"))
    call = next(ln for ln in lines if ln.startswith("curl") and "$KEY" in ln)
    return new.split("#")[0].strip(), call.split("   #")[0].strip()


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_the_readme_key_steps_work(tmp_path):
    new, call = readme_key_commands()
    exe = str(Path(sys.executable).parent / "grasp-service")
    out = subprocess.run([exe, *shlex.split(new)[1:]], capture_output=True, text=True, check=True).stdout
    key = out.split("key:", 1)[1].split()[0]
    line = out.split("file line:", 1)[1].strip()
    (tmp_path / "keys.txt").write_text(line + "\n")
    env = {"GRASP_API_KEYS_FILE": str(tmp_path / "keys.txt"), "GRASP_WORKERS": "0"}
    with ServiceProcess(tmp_path / "data", env=env) as s:
        cmd = call.replace("127.0.0.1:8000", f"127.0.0.1:{s.port}")
        keyed = subprocess.run(["bash", "-c", cmd], env={**os.environ, "KEY": key}, capture_output=True, text=True,
                               timeout=60, check=True)
        assert json.loads(keyed.stdout) == {"jobs": []}
        unkeyed = subprocess.run(["bash", "-c", cmd], env={**os.environ, "KEY": "gsk_nope"}, capture_output=True,
                                 text=True, timeout=60, check=True)
        assert json.loads(unkeyed.stdout)["error"]["code"] == "unauthenticated"
    assert key not in s.log()
