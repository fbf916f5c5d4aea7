"""Fixtures shared by every test folder (helpers live in ``tests/helpers``): the shipped model bundle and one with
random-weight networks, each loaded once per session; an in-process client; one torch thread for the run; a real
redis-server for the Celery queue's tests (started on first use)."""

from __future__ import annotations

import pytest
import torch

from service.core.bundle import ModelBundle
from tests.helpers.checkpoints import random_checkpoints
from tests.helpers.clients import bundle_with_checkpoints, make_client
from tests.helpers.redis_server import RedisServer


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test that starts a real server process (``e2e``) is ``slow`` too: ``pytest -m "not slow"`` is the quick
    subset."""
    for item in items:
        if item.get_closest_marker("e2e") is not None:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """Torch runs on one thread in the tests, as the service does by default (GRASP_TORCH_THREADS); restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def isolated_torch_rng():
    """A test that seeds or draws from torch's global generator does not change what the next one draws."""
    with torch.random.fork_rng(devices=[]):
        yield


@pytest.fixture(scope="session")
def bundle() -> ModelBundle:
    """The shipped assets and checkpoints, loaded once. Tests must not change it (use their own bundle to)."""
    return ModelBundle.load(torch_threads=1)


@pytest.fixture(scope="session")
def random_bundle(tmp_path_factory) -> ModelBundle:
    """The shipped assets with random-weight networks (tests of the plumbing, not of the trained weights)."""
    return bundle_with_checkpoints(random_checkpoints(tmp_path_factory.mktemp("random-checkpoints")))


@pytest.fixture(scope="module")
def client():
    with make_client() as c:
        yield c


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory):
    """One redis-server (AOF on) for the session; each user takes a database of its own (``fresh_url()``)."""
    with RedisServer(tmp_path_factory.mktemp("redis")) as server:
        yield server
