"""End to end: a real `grasp-service serve` process on a free port, driven with the README's own curl command."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import httpx
import pytest

from tests.helpers.paths import ROOT
from tests.helpers.processes import ServiceProcess

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ServiceProcess(tmp_path_factory.mktemp("e2e-data")) as service:
        yield service.port, service.base_url


def readme_curl_command() -> str:
    """The README's curl example that posts the bundled shelf scene."""
    text = (ROOT / "README.md").read_text()
    lines = [ln for ln in text.splitlines() if ln.startswith("curl") and "reaching_field_shelf.json" in ln]
    assert lines, "README.md must show a curl example posting openapi/examples/reaching_field_shelf.json"
    return lines[0]


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_readme_curl_example_against_a_real_server(server):
    port, _ = server
    cmd = readme_curl_command().replace("127.0.0.1:8000", f"127.0.0.1:{port}")
    assert re.search(rf"127\.0\.0\.1:{port}", cmd)
    out = subprocess.run(["bash", "-c", cmd], cwd=ROOT, capture_output=True, text=True, timeout=60, check=True)
    body = json.loads(out.stdout)
    assert len(body["samples"]) == 5
    assert all(s["direction"][1] < 0 for s in body["samples"])  # out of the shelf's open front
    assert body["stats"]["counts"]["wiggle_room"] == 106


def test_real_server_contract(server):
    _, base = server
    example = json.loads((ROOT / "openapi/examples/reaching_field_shelf.json").read_text())
    with httpx.Client(base_url=base, timeout=30) as c:
        assert c.get("/healthz").json()["status"] == "ok"
        a = c.post("/v1/reaching-field", json=example).json()
        b = c.post("/reaching-field", json=example).json()
        assert a["samples"] == b["samples"]
        assert b["stats"]["scene_cache"] == "hit"
        r = c.post("/v1/reaching-field", content=b"{", headers={"content-type": "application/json"})
        assert r.status_code == 400 and r.json()["error"]["code"] == "malformed_json"
        assert c.get("/docs").status_code == 200
        assert c.get("/openapi.json").json()["info"]["title"] == "Whole-body grasp service"
