"""A real service process for end-to-end and fault tests (:mod:`service.service_process`), by default the installed
``grasp-service serve`` script run on this checkout."""

from __future__ import annotations

import sys
from pathlib import Path

from service.service_process import ServiceProcess as _ServiceProcess
from service.service_process import free_port
from tests.helpers.paths import ROOT

__all__ = ["ServiceProcess", "free_port"]


class ServiceProcess(_ServiceProcess):
    """:class:`service.service_process.ServiceProcess` on this checkout; the command defaults to the console script."""

    def __init__(self, data_dir: Path, *, command: list[str] | None = None, port: int | None = None,
                 env: dict[str, str] | None = None, host: str = "127.0.0.1") -> None:
        super().__init__(data_dir, tree=ROOT, command=command or [str(Path(sys.executable).parent / "grasp-service"),
                                                                  "serve"], port=port, env=env, host=host)
