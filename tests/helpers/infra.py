"""What a test needs from the machine (a redis-server, root with ``ip netns``), and what happens when it is missing:
a skip, or a failure for what ``GRASP_TEST_REQUIRE`` names (CI sets ``GRASP_TEST_REQUIRE=redis,netns``)."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest


def require(what: str, available: bool, why: str) -> None:
    """Skip (or fail, when ``what`` is required) unless ``available``."""
    if available:
        return
    required = {w.strip() for w in os.environ.get("GRASP_TEST_REQUIRE", "").split(",") if w.strip()}
    if what in required:
        pytest.fail(f"{what} is required here (GRASP_TEST_REQUIRE) but {why}")
    pytest.skip(why)


def require_redis() -> str:
    """The path of ``redis-server``."""
    path = shutil.which("redis-server")
    require("redis", path is not None, "redis-server is not installed (Debian: apt-get install redis-server)")
    return path


def netns_possible() -> bool:
    """Root, iproute2, and a network namespace can actually be made here."""
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("unshare") is None:
        return False
    name = f"grasp-probe-{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True).returncode == 0
    if made:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return made


def require_netns() -> None:
    require("netns", netns_possible(), "network namespaces need root, iproute2 and util-linux (`ip netns add` failed "
            "or is missing)")
