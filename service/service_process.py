"""A service as a child process (``grasp-service serve`` or another command) on its own free port and data folder,
for benchmarks and end-to-end tests: start and wait until it is ready, stop gracefully, kill, read its log and the
resident memory of it and its worker.

Output goes to ``data_dir/serve.log`` (a pipe nobody reads would block a chatty server).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from service.core.paths import REPO_ROOT


def free_port() -> int:
    """A TCP port free on loopback now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_memory_mb(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM (peak) of a process, and from ``smaps_rollup`` its proportional share (Pss: shared pages
    divided among the processes that map them) and its private pages, MiB (NaN when it is gone)."""
    out = {}
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0]) / 1024.0
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
            key, _, value = line.partition(":")
            if key in ("Pss", "Private_Clean", "Private_Dirty"):
                out[key] = int(value.split()[0]) / 1024.0
    nan = float("nan")
    return {"rss_mb": out.get("VmRSS", nan), "peak_rss_mb": out.get("VmHWM", nan), "pss_mb": out.get("Pss", nan),
            "private_mb": out.get("Private_Clean", nan) + out.get("Private_Dirty", nan)}


def children(pid: int) -> list[int]:
    """The pids whose parent is ``pid``."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                stat = (entry / "stat").read_text()
                if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(entry.name))
    return out


class ServiceProcess:
    """``command`` (default ``python -m service.cli serve``) run in checkout ``tree`` (its ``service`` package first on
    ``PYTHONPATH``) on ``host`` and a free port, with ``data_dir`` as ``GRASP_DATA_DIR``; start, SIGKILL, restart on
    the same folder."""

    def __init__(self, data_dir: Path, *, tree: Path = REPO_ROOT, command: list[str] | None = None,
                 port: int | None = None, env: dict[str, str] | None = None, host: str = "127.0.0.1") -> None:
        self.data_dir, self.tree = Path(data_dir), Path(tree)
        self.host = host
        self.port = port or free_port()
        self.command = command or [sys.executable, "-m", "service.cli", "serve"]
        self.env = {**os.environ, "GRASP_HOST": host, "GRASP_PORT": str(self.port),
                    "GRASP_DATA_DIR": str(self.data_dir), "GRASP_LOG_LEVEL": "warning",
                    "PYTHONPATH": os.pathsep.join(p for p in (str(self.tree), os.environ.get("PYTHONPATH")) if p),
                    **(env or {})}
        self.proc: subprocess.Popen | None = None
        self.log_path = self.data_dir / "serve.log"
        self.start_s = float("nan")  # how long the last start took until ready

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def start(self, timeout_s: float = 120.0, *, wait_for_worker: bool = False) -> ServiceProcess:
        """Start and wait until ``/readyz`` answers 200 (and, with ``wait_for_worker``, a worker logged once more
        that it serves: its models loaded and warm); the seconds that took are ``start_s``."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        served_before = self.log().count(" serving ")
        t0 = time.perf_counter()
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(self.command, cwd=self.tree, env=self.env, stdout=log,
                                         stderr=subprocess.STDOUT)
        while time.perf_counter() - t0 < timeout_s:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the service exited with {self.proc.returncode}:\n{self.log()[-4000:]}")
            with contextlib.suppress(httpx.HTTPError):
                if ((not wait_for_worker or self.log().count(" serving ") > served_before)
                        and httpx.get(f"{self.base_url}/readyz", timeout=2).status_code == 200):
                    self.start_s = time.perf_counter() - t0
                    return self
            time.sleep(0.2)
        self.kill()
        raise RuntimeError(f"the service was not ready in {timeout_s:.0f} s:\n{self.log()[-4000:]}")

    def kill(self) -> None:
        """SIGKILL: no shutdown handler runs (a crash); its workers notice and exit on their own."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self, timeout_s: float = 30.0) -> None:
        """SIGINT (a graceful shutdown), then SIGKILL if it does not stop in time."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()

    def worker_pid(self) -> int | None:
        """The embedded worker (the service's spawned child that is not multiprocessing's resource tracker)."""
        for pid in children(self.proc.pid):
            with contextlib.suppress(OSError):
                if b"resource_tracker" not in Path(f"/proc/{pid}/cmdline").read_bytes():
                    return pid
        return None

    def memory(self) -> dict[str, dict[str, float]]:
        """Resident memory of the API process and of its worker (:func:`proc_memory_mb`)."""
        worker = self.worker_pid()
        return {"api": proc_memory_mb(self.proc.pid),
                "worker": proc_memory_mb(worker if worker else -1)}

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
