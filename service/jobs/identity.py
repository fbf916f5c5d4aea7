"""Who a worker process is, as far as another process can check: the host it runs on and whether its pid lives.

A pid only means something inside one pid namespace of one boot, so the host key joins the host name, the kernel's
boot id and the pid namespace: two containers with the same host name (``--network host``) get different keys.
"""

from __future__ import annotations

import functools
import os
import socket
from pathlib import Path


@functools.cache
def host_key() -> str:
    """``hostname/boot-id/pid-namespace``: processes with equal keys can test each other's pids."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        boot = "?"
    try:
        namespace = str(os.stat("/proc/self/ns/pid").st_ino)
    except OSError:
        namespace = "?"
    return f"{socket.gethostname()}/{boot}/{namespace}"


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists here (a zombie counts as gone only once reaped)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
