"""Shared fixtures: an in-process app client, mesh-to-JSON helpers, constructed scenes."""

from __future__ import annotations

import tempfile

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient

from service.api.app import create_app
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


def make_client(**settings) -> TestClient:
    """An in-process client of a fresh app; job records go to a temporary folder unless ``data_dir`` is given, and
    no worker process runs unless ``workers`` is given."""
    settings.setdefault("data_dir", tempfile.mkdtemp(prefix="grasp-test-"))
    settings.setdefault("workers", 0)  # jobs stay queued: no worker process per test module unless asked for
    return TestClient(create_app(Settings(**settings)))


@pytest.fixture(scope="module")
def client():
    with make_client() as c:
        yield c


def lean_hand(model, *, correctives: bool = False, seed: int = 0):
    """A MANO model (a copy given random pose correctives if asked: the stand-in has none) and its lean forward."""
    import copy

    import torch

    from service.core.bodies.lean_mano import SkinnedHand

    model = copy.deepcopy(model)
    if correctives:
        model.posedirs = 0.01 * torch.randn(model.posedirs.shape, generator=torch.Generator().manual_seed(seed))
    return model, SkinnedHand(model)
