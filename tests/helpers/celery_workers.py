"""Real Celery workers for the queue's tests: ``grasp-service worker`` with ``GRASP_QUEUE=celery`` serving the
tests' job kinds, each in its own process group so that a test can SIGKILL the whole worker (a machine dying) or
one pool process (a crash)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from service.jobs.redis_store import RedisJobStore
from tests.helpers.paths import ROOT


def children(pid: int) -> list[int]:
    """The pids whose parent is ``pid``."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


class CeleryWorker:
    """One ``grasp-service worker`` (``concurrency`` pool processes) on ``redis_url``; log in ``folder``."""

    def __init__(self, folder: Path, redis_url: str, *, concurrency: int = 1, env: dict[str, str] | None = None,
                 prefix: list[str] | None = None, kinds: str = "tests.helpers.job_kinds:TEST_KINDS",
                 name: str = "worker") -> None:
        self.folder = Path(folder)
        self.redis_url = redis_url
        self.concurrency = concurrency
        self.prefix = prefix or []
        self.kinds = kinds
        self.log_path = self.folder / f"{name}.log"
        self.env = {**os.environ, "GRASP_QUEUE": "celery", "GRASP_REDIS_URL": redis_url, "GRASP_DEVICE": "cpu",
                    "GRASP_LOG_LEVEL": "info",
                    "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
                    **(env or {})}
        self.proc: subprocess.Popen | None = None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def pool_pids(self) -> list[int]:
        return children(self.proc.pid) if self.proc is not None and not self.prefix else []

    def start(self, timeout_s: float = 180.0, *, wait: bool = True) -> CeleryWorker:
        """Start; with ``wait``, return once its pool processes have loaded their models and beat in Redis."""
        self.folder.mkdir(parents=True, exist_ok=True)
        store = RedisJobStore(self.redis_url)
        before = store.worker_names(within_s=3600)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                [*self.prefix, sys.executable, "-m", "service.cli", "worker", f"--concurrency={self.concurrency}",
                 f"--kinds={self.kinds}"], cwd=ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True)
        try:
            deadline = time.monotonic() + timeout_s
            while wait:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"the worker exited with {self.proc.returncode}:\n{self.log()[-4000:]}")
                new = store.worker_names(within_s=5) - before
                if len(new) >= self.concurrency:
                    break
                if time.monotonic() > deadline:
                    self.kill()
                    raise RuntimeError(f"the worker was not ready in {timeout_s:.0f} s:\n{self.log()[-4000:]}")
                time.sleep(0.2)
        finally:
            store.close()
        return self

    def kill(self) -> None:
        """SIGKILL to the worker's whole process group: the main process and its pool die at once."""
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self, timeout_s: float = 30.0) -> None:
        """SIGTERM (Celery's warm shutdown: running jobs finish), then SIGKILL if it takes too long."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
        if _group_alive(self.proc.pid):  # pool processes that outlived their main process
            os.killpg(self.proc.pid, signal.SIGKILL)

    def __enter__(self) -> CeleryWorker:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True
