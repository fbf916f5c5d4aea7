"""The caches of service/core/cache.py: the in-memory LRU's byte bound and the disk cache (round trips, partial and
corrupt files, other keys' files, the size bound, several processes writing at once)."""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import numpy as np
import pytest

from service.core.cache import DISK_FORMAT, DiskCache, LRUCache, array_bytes, on_disk


def arrays(n: int, value: float = 1.0) -> dict[str, np.ndarray]:
    return {"values": np.full(n, value, dtype=np.float32), "shape": np.array([n])}


def test_the_lru_also_keeps_to_its_byte_bound_measuring_values_as_they_grow():
    cache = LRUCache(8, max_bytes=1000, sizeof=lambda v: v.nbytes)
    a = cache.get("a", lambda: np.zeros(50))  # 400 bytes
    cache.get("b", lambda: np.zeros(50))
    assert len(cache) == 2
    a.resize(100, refcheck=False)  # "a" grew in place to 800 bytes: the next use measures it again
    cache.get("b", lambda: None)
    assert list(cache._items) == ["b"] and cache.evicted == 1
    cache.get("c", lambda: np.zeros(500))  # bigger than the bound alone: the newest always stays
    assert list(cache._items) == ["c"]
    assert array_bytes(np.zeros(3), [np.zeros(2, np.float32)], {"x": np.zeros(1)}, "text") == 24 + 8 + 8


def test_disk_cache_round_trip_hits_and_the_file_layout(tmp_path):
    store = DiskCache(tmp_path)
    built = []

    def build():
        built.append(1)
        return 7.0

    encode = lambda v: arrays(10, v)  # noqa: E731
    decode = lambda a: float(a["values"][0])  # noqa: E731
    assert store.get_or_build("kind", "key-1", build, encode, decode) == (7.0, False)
    assert store.get_or_build("kind", "key-1", build, encode, decode) == (7.0, True)
    assert DiskCache(tmp_path).get_or_build("kind", "key-1", build, encode, decode) == (7.0, True)  # another process
    assert built == [1] and store.hits == 1 and store.misses == 1
    path = store.path("kind", "key-1")
    assert path.parent == tmp_path / f"v{DISK_FORMAT}" / "kind" and path.suffix == ".npz"
    assert not list(path.parent.glob("*.tmp"))
    assert on_disk(None, "kind", "key-1", lambda: 3.0, encode, decode) == 3.0  # no store: just the build


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "another key", "undecodable"])
def test_partial_corrupt_and_foreign_files_are_ignored_and_rebuilt(tmp_path, damage):
    store = DiskCache(tmp_path)
    store.store("kind", "key", arrays(1000))
    path = store.path("kind", "key")
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "garbage":
        path.write_bytes(os.urandom(2000))
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "another key":
        DiskCache(tmp_path).store("kind", "other", arrays(1000, 5.0))
        os.replace(store.path("kind", "other"), path)
    else:
        np.savez(path, something_else=np.zeros(3))
    value, hit = store.get_or_build("kind", "key", lambda: 2.0, lambda v: arrays(1000, v),
                                    lambda a: float(a["values"][0]))
    assert (value, hit) == (2.0, False) and store.failures == 1
    assert store.load("kind", "key")["values"][0] == 2.0  # rebuilt and written again


def test_the_folder_keeps_to_its_size_dropping_least_recently_used_files_first(tmp_path):
    store = DiskCache(tmp_path, max_bytes=10**9)
    store.store("k", "x", arrays(10_000))
    store.max_bytes = int(2.5 * store.path("k", "x").stat().st_size)  # room for two and a half entries
    (tmp_path / f"v{DISK_FORMAT - 1}" / "k").mkdir(parents=True)  # a file of an older layout goes first
    (tmp_path / f"v{DISK_FORMAT - 1}" / "k" / "stale.npz").write_bytes(b"0" * 100)
    t = time.time()
    for i, key in enumerate(["a", "b"]):
        store.store("k", key, arrays(10_000))
        os.utime(store.path("k", key), (t - 100 + i, t - 100 + i))
    os.utime(store.path("k", "x"), (t - 200, t - 200))
    assert store.load("k", "x") is not None  # a hit makes "x" the most recently used
    store.store("k", "c", arrays(10_000))
    left = {p.stem for p in tmp_path.rglob("*.npz")}
    assert {store.path("k", key).stem for key in ("x", "c")} <= left and store.path("k", "a").stem not in left
    assert "stale" not in left
    tmp = store.path("k", "x").parent / ".crashed.tmp"
    tmp.write_bytes(b"partial")
    os.utime(tmp, (t - 7200, t - 7200))
    store.trim()
    assert not tmp.exists()


def _writer(root: str, worker: int, rounds: int) -> int:
    store = DiskCache(root, max_bytes=64 << 20)
    bad = 0
    for i in range(rounds):
        key = f"key-{i % 3}"
        store.store("k", key, arrays(20_000, float(i % 3)))
        loaded = store.load("k", key)
        if loaded is not None and not (loaded["values"] == float(i % 3)).all():
            bad += 1
    return bad + store.failures


def test_several_processes_writing_the_same_keys_never_read_a_partial_file(tmp_path):
    ctx = mp.get_context("spawn")
    with ctx.Pool(3) as pool:
        bad = pool.starmap(_writer, [(str(tmp_path), w, 40) for w in range(3)])
    assert bad == [0, 0, 0]
    assert not list(tmp_path.rglob("*.tmp"))
