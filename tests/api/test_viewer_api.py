"""The viewer, the docs pages and their assets, the sample scenes and the avatar route's answers, in process: pages
that load only this service's files, the committed bundle as ``web/build.mjs`` recorded it, samples that are valid
whole-body requests, and the avatar route's errors in the one envelope."""

from __future__ import annotations

import hashlib
import json
import re

import pytest

from service.api.routers.viewer import STATIC_DIR
from service.schemas.wholebody import WholeBodyRequest
from tests.helpers.clients import error
from tests.helpers.paths import ROOT

BUNDLE = STATIC_DIR / "bundle"


def local_refs(html: str) -> list[str]:
    return re.findall(r"""(?:src|href)=["']([^"']+)["']""", html) + re.findall(r"url: ?['\"]([^'\"]+)", html)


@pytest.mark.parametrize("path", ["/viewer", "/docs", "/redoc"])
def test_pages_load_only_files_of_this_service(client, path):
    r = client.get(path)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "connect-src 'self'" in r.headers["content-security-policy"]
    refs = local_refs(r.text)
    assert refs and all(ref.startswith("/") for ref in refs if not ref.startswith("#")), refs
    assert "cdn." not in r.text and "googleapis" not in r.text
    for ref in refs:
        if ref.startswith("/static/"):
            assert client.get(ref).status_code == 200, ref


def test_the_committed_bundle_is_the_recorded_build():
    manifest = json.loads((BUNDLE / "MANIFEST.json").read_text())
    lock = json.loads((ROOT / "web/package-lock.json").read_text())["packages"]
    for package, version in manifest["packages"].items():
        assert lock[f"node_modules/{package}"]["version"] == version, package
    assert {"viewer.js", "swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js"} <= set(manifest["files"])
    for name, digest in manifest["files"].items():
        assert hashlib.sha256((BUNDLE / name).read_bytes()).hexdigest() == digest, name


def test_samples_are_ready_whole_body_requests(client):
    listed = client.get("/v1/samples").json()["samples"]
    assert listed[0]["name"] == "mug_on_shelf" and all(s["object_faces"] > 0 for s in listed)
    body = client.get("/v1/samples/mug_on_shelf").json()
    req = WholeBodyRequest.model_validate(body)
    assert req.hand == "right" and req.object.mesh.format == "ply" and req.seed is not None
    assert client.get("/samples").status_code == 200  # the unversioned alias
    err = error(client.get("/v1/samples/nope"), 404, "sample_not_found")
    assert "mug_on_shelf" in err["details"]["samples"]


def test_avatar_routes_answer_in_the_error_envelope(client):
    error(client.get("/v1/jobs/nope/avatar.glb"), 404, "job_not_found")
    error(client.get("/v1/jobs/nope/scene.glb?rigged=true"), 404, "job_not_found")
    error(client.get("/v1/jobs/nope/avatar.glb?influences=5"), 422, "invalid_request", "query.influences")
    error(client.get("/v1/jobs/nope/avatar.glb?sample=-1"), 422, "invalid_request", "query.sample")


def test_openapi_documents_the_avatar_the_viewer_and_the_samples(client):
    doc = client.get("/openapi.json").json()
    paths = doc["paths"]
    assert {"/v1/jobs/{job_id}/avatar.glb", "/viewer", "/v1/samples", "/v1/samples/{name}"} <= set(paths)
    avatar = paths["/v1/jobs/{job_id}/avatar.glb"]["get"]
    assert {p["name"] for p in avatar["parameters"]} == {"job_id", "sample", "influences"}
    assert "X-Skinning-Error-Max-Mm" in avatar["responses"]["200"]["headers"]
    scene = paths["/v1/jobs/{job_id}/scene.glb"]["get"]
    assert {"rigged", "influences"} <= {p["name"] for p in scene["parameters"]}
    assert "/docs" not in paths and "/redoc" not in paths
