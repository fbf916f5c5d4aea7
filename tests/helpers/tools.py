"""External tools some tests drive (Node's glTF validator, Debian's Chromium): skip with the reason where one is
missing on a developer's machine, fail where it is missing in CI (``CI`` set), which must install them."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.helpers.paths import ROOT

WEB = ROOT / "web"
CHROMIUM = Path("/usr/bin/chromium")


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def require(available: bool, what: str, how: str) -> None:
    """Skip (locally) or fail (in CI) unless ``available``."""
    if available:
        return
    if in_ci():
        pytest.fail(f"{what} is missing in CI; .ci/run must install it ({how})")
    pytest.skip(f"{what} is not installed here ({how})")


def require_validator() -> None:
    require(shutil.which("node") is not None and (WEB / "node_modules" / "gltf-validator").is_dir(),
            "the Khronos glTF validator (Node + web/node_modules)", "npm ci --prefix web")


def validate_gltf(*paths: Path) -> list[dict]:
    """The validator's report of each file: ``{file, errors, warnings, infos, hints, messages}``."""
    require_validator()
    out = subprocess.run(["node", str(WEB / "validate.mjs"), *map(str, paths)], capture_output=True, text=True,
                         timeout=120)
    reports = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert len(reports) == len(paths), out.stdout + out.stderr
    return reports


def require_chromium() -> None:
    require(CHROMIUM.is_file(), "Debian's Chromium (/usr/bin/chromium)", "apt-get install -y chromium")
