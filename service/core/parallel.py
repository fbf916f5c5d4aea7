"""Work on a machine's cores: a kernel compiled with ``nogil``, or a kd-tree query that releases the GIL, runs on
contiguous chunks of its range in a few Python threads. (numba's own parallel loops need a threading layer that is
both thread-safe — the API serves requests from a thread pool — and present: OpenMP's needs the system's libgomp,
and the workqueue fallback aborts on concurrent launches.)"""

from __future__ import annotations

import itertools
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # (not on Linux)
        return max(1, os.cpu_count() or 1)


def run_chunks(kernel: Callable[[int, int], object], n: int, *, min_chunk: int = 1) -> None:
    """``kernel(lo, hi)`` over ``[0, n)`` in one contiguous chunk per core (none smaller than ``min_chunk``); the
    chunks must write disjoint outputs. Small ranges, and one core, run in the calling thread."""
    k = min(cores(), max(1, n // max(1, min_chunk)))
    if k <= 1:
        kernel(0, n)
        return
    pool = _pool()
    bounds = [round(n * i / k) for i in range(k + 1)]
    futures = [pool.submit(kernel, lo, hi) for lo, hi in itertools.pairwise(bounds)]
    for f in futures:
        f.result()


def _pool() -> ThreadPoolExecutor:
    """The process's kernel threads, made once (two first users at once get the same pool)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=cores(), thread_name_prefix="kernels")
        return _POOL


def query_chunks(tree: Any, points: np.ndarray, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
    """``tree.query(points, **kwargs)`` of a kd-tree that releases the GIL (pykdtree), on chunks of the points in
    threads: the same answers. (pykdtree's own OpenMP threads follow torch's thread count, one in the service.)"""
    points = np.ascontiguousarray(points)
    if len(points) < 2 * QUERY_CHUNK or cores() == 1:
        return tree.query(points, **kwargs)
    parts: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def chunk(lo: int, hi: int) -> None:
        parts[lo] = tree.query(points[lo:hi], **kwargs)

    run_chunks(chunk, len(points), min_chunk=QUERY_CHUNK)
    order = sorted(parts)
    return (np.concatenate([parts[k][0] for k in order]), np.concatenate([parts[k][1] for k in order]))


QUERY_CHUNK = 16384  # points per thread at least: smaller queries run in the calling thread (the split costs more)
