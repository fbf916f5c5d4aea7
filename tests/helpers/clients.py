"""In-process app clients and request helpers: meshes as JSON, request bodies, error-envelope checks."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.core.bundle import ModelBundle
from service.settings import Settings


def mesh_json(mesh: trimesh.Trimesh) -> dict:
    """A MeshIn with inline arrays."""
    return {"vertices": np.asarray(mesh.vertices).tolist(), "faces": np.asarray(mesh.faces).tolist()}


def field_request(obj: trimesh.Trimesh, receptacle: trimesh.Trimesh | None = None, **extra) -> dict:
    body: dict = {"object": {"mesh": mesh_json(obj)}}
    if receptacle is not None:
        body["receptacle"] = {"mesh": mesh_json(receptacle)}
    body.update(extra)
    return body


def make_client(*, bundle: ModelBundle | None = None, checkpoint_dir: Path | None = None,
                **settings: Any) -> TestClient:
    """An in-process client of a fresh app (the one way the tests build one). Job records go to a temporary folder
    unless ``data_dir`` is given, and no worker process runs unless ``workers`` is given. ``bundle`` is injected
    (else the app loads its own at startup); ``checkpoint_dir`` gives the app a fresh bundle whose networks come from
    there (e.g. :func:`~tests.helpers.checkpoints.random_checkpoints`)."""
    settings.setdefault("data_dir", tempfile.mkdtemp(prefix="grasp-test-"))
    settings.setdefault("workers", 0)  # jobs stay queued: no worker process per test module unless asked for
    if checkpoint_dir is not None:
        bundle = bundle_with_checkpoints(checkpoint_dir)
    return TestClient(create_app(Settings(**settings), bundle=bundle))


def bundle_with_checkpoints(checkpoint_dir: Path, **load: Any) -> ModelBundle:
    """A fresh ModelBundle (one torch thread) whose networks load from ``checkpoint_dir``."""
    bundle = ModelBundle.load(**{"torch_threads": 1, **load})
    bundle.checkpoint_dir = Path(checkpoint_dir)
    return bundle


def error(r, status: int, code: str, field: str | None = None) -> dict:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"} and {"code", "message", "details"} <= set(body["error"])
    assert body["error"]["code"] == code, body
    if field is not None:
        details = body["error"]["details"]
        fields = [d["field"] for d in details] if isinstance(details, list) else [details.get("field")]
        assert field in fields, body
    return body["error"]


def set_field(path: str, value):
    def mutate(body):
        node = body
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node[k]
        last = keys[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return mutate
