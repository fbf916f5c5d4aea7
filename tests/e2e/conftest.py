"""One real ``grasp-service serve`` for the end-to-end tests of the client, the avatar files and the viewer (one
worker), started once per session; each of those modules submits the jobs it needs."""

from __future__ import annotations

import pytest

from service.core.bundle import network_path
from service.settings import Settings
from service.usecases.wholebody import NETWORKS_USED
from tests.helpers.processes import ServiceProcess

HAS_CHECKPOINTS = all(network_path(n, Settings().model_dir)[0].is_file() for n in NETWORKS_USED)
needs_checkpoints = pytest.mark.skipif(not HAS_CHECKPOINTS, reason="needs the cgrasp, refinenet and creach "
                                       "checkpoints (shipped, or in GRASP_MODEL_DIR)")


@pytest.fixture(scope="session")
def served(tmp_path_factory):
    env = {"GRASP_WORKERS": "1", "GRASP_JOB_HEARTBEAT_TIMEOUT_S": "10"}
    with ServiceProcess(tmp_path_factory.mktemp("served"), env=env) as s:
        yield s
