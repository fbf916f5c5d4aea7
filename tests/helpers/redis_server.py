"""A real ``redis-server`` for the Celery queue's tests: its own port and folder, AOF on; killed and restarted on the
same folder by the fault tests."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import redis

from tests.helpers.infra import require_redis
from tests.helpers.processes import free_port


class RedisServer:
    """``redis-server`` on ``host`` (loopback unless a test's network namespace says otherwise)."""

    def __init__(self, folder: Path, *, port: int | None = None, host: str = "127.0.0.1",
                 prefix: list[str] | None = None) -> None:
        self.binary = require_redis()
        self.folder = Path(folder)
        self.port = port or free_port()
        self.host = host
        self.prefix = prefix or []  # e.g. ip netns exec NS
        self.proc: subprocess.Popen | None = None
        self._next_db = 0

    def url(self, db: int = 0) -> str:
        return f"redis://{self.host}:{self.port}/{db}"

    def fresh_url(self) -> str:
        """A database no test used yet (64 per server)."""
        db = self._next_db
        self._next_db += 1
        assert db < 64, "a test server has 64 databases"
        return self.url(db)

    def start(self, timeout_s: float = 20.0) -> RedisServer:
        self.folder.mkdir(parents=True, exist_ok=True)
        log = open(self.folder / "redis.log", "ab")  # noqa: SIM115 (the server owns it while it runs)
        self.proc = subprocess.Popen(
            [*self.prefix, self.binary, "--port", str(self.port), "--bind", self.host, "--dir", str(self.folder),
             "--appendonly", "yes", "--appendfsync", "everysec", "--save", "", "--protected-mode", "no",
             "--databases", "64"],
            stdout=log, stderr=subprocess.STDOUT)
        client = redis.Redis(host=self.host, port=self.port, socket_connect_timeout=1)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"redis-server exited: {(self.folder / 'redis.log').read_text()[-2000:]}")
            try:
                if client.ping():
                    return self
            except redis.exceptions.RedisError:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not answer")

    def kill(self) -> None:
        """SIGKILL: what an acknowledged write survives is what the AOF holds."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.kill()

    def __enter__(self) -> RedisServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
