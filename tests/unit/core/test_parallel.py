"""Work on chunks in threads: every index once, and kd-tree answers the same as one query."""

from __future__ import annotations

import threading
import time

import numpy as np
from pykdtree.kdtree import KDTree

from service.core.parallel import QUERY_CHUNK, query_chunks, run_chunks


def test_run_chunks_covers_the_range_once_in_contiguous_chunks():
    for n in (0, 1, 7, 1000, 100_003):
        seen = np.zeros(n, dtype=np.int64)
        lock, chunks = threading.Lock(), []

        def kernel(lo: int, hi: int, seen: np.ndarray = seen, lock: threading.Lock = lock,
                   chunks: list = chunks) -> None:
            seen[lo:hi] += 1
            with lock:
                chunks.append((lo, hi))

        run_chunks(kernel, n, min_chunk=64)
        assert (seen == 1).all()
        assert all(lo < hi for lo, hi in chunks) or n == 0


def test_query_chunks_answers_as_one_query():
    rng = np.random.default_rng(0)
    tree = KDTree(rng.uniform(-1, 1, (5000, 3)), leafsize=16)
    pts = rng.uniform(-1.2, 1.2, (5 * QUERY_CHUNK + 17, 3))
    for kwargs in ({"k": 1}, {"k": 4, "distance_upper_bound": 0.05}):
        d, i = query_chunks(tree, pts, **kwargs)
        d0, i0 = tree.query(pts, **kwargs)
        assert np.array_equal(d, d0) and np.array_equal(i, i0)


def test_first_users_at_once_share_one_pool(monkeypatch):
    from service.core import parallel

    monkeypatch.setattr(parallel, "_POOL", None)
    made, start = [], threading.Barrier(8)
    real = parallel.ThreadPoolExecutor

    def counting(*args, **kwargs):  # slow to make: without the lock every waiting thread would make its own
        made.append(1)
        time.sleep(0.05)
        return real(*args, **kwargs)

    monkeypatch.setattr(parallel, "ThreadPoolExecutor", counting)
    pools = []

    def first_use() -> None:
        start.wait()
        pools.append(parallel._pool())

    threads = [threading.Thread(target=first_use) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(made) == 1 and len({id(p) for p in pools}) == 1
    parallel._POOL.shutdown()
