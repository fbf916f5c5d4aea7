"""Caches of derived data, in one place: an LRU of things built from request meshes, keyed by their content; data
derived once per object (a hand model's compiled arrays, an object's grids) that lives as long as the object; and a
folder of arrays that outlives the process (:class:`DiskCache`), so that a restarted service or another worker loads
what one process built.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np
import trimesh

T = TypeVar("T")
log = logging.getLogger("service.cache")


class LRUCache(Generic[T]):
    """Thread-safe least-recently-used cache by string key; ``maxsize`` 0 disables caching. With ``max_bytes`` and a
    ``sizeof`` (a value's resident bytes, measured again on each use since values may grow: a scene builds its grids
    on first use), the least recently used values also go while the rest holds more than ``max_bytes`` (the newest
    always stays)."""

    def __init__(self, maxsize: int = 32, *, max_bytes: int = 0, sizeof: Callable[[T], int] | None = None) -> None:
        self.maxsize = maxsize
        self.max_bytes = max_bytes if sizeof is not None else 0
        self.sizeof = sizeof
        self._items: OrderedDict[str, T] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0
        self.evicted = 0

    def get_or_build(self, key: str, build: Callable[[], T]) -> tuple[T, bool]:
        """The cached value for ``key`` and True, or ``build()``'s (stored) and False. Builds run outside the lock,
        so two threads may build the same key at once; the later one is kept."""
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
                self.hits += 1
                self._trim()
                return value, True
            self.misses += 1
        value = build()
        if self.maxsize > 0:
            with self._lock:
                self._items[key] = value
                self._items.move_to_end(key)
                self._trim()
        return value, False

    def _trim(self) -> None:
        while len(self._items) > self.maxsize:
            self._items.popitem(last=False)
            self.evicted += 1
        if self.max_bytes:
            while len(self._items) > 1 and self.nbytes() > self.max_bytes:
                self._items.popitem(last=False)
                self.evicted += 1

    def nbytes(self) -> int:
        """The values' resident bytes as ``sizeof`` measures them (0 without it)."""
        return sum(self.sizeof(v) for v in self._items.values()) if self.sizeof is not None else 0

    def get(self, key: str, build: Callable[[], T]) -> T:
        """:meth:`get_or_build` without the hit flag."""
        return self.get_or_build(key, build)[0]

    def __len__(self) -> int:
        return len(self._items)


def array_bytes(*values: Any) -> int:
    """Bytes held by the numpy arrays and torch tensors among ``values`` (and in dicts, lists and tuples of them)."""
    total = 0
    for v in values:
        if isinstance(v, np.ndarray):
            total += v.nbytes
        elif hasattr(v, "untyped_storage") and hasattr(v, "element_size"):  # a torch tensor
            total += v.numel() * v.element_size()
        elif isinstance(v, dict):
            total += array_bytes(*v.values())
        elif isinstance(v, list | tuple):
            total += array_bytes(*v)
    return total


def mesh_key(kind: str, *meshes: trimesh.Trimesh, extra: str = "") -> str:
    """Cache key of data of ``kind`` derived from these meshes: their content hashes (and ``extra``)."""
    from service.core.geometry.mesh import content_hash  # (geometry's scenes use this module's caches)

    parts = [content_hash(np.asarray(m.vertices), np.asarray(m.faces)) for m in meshes]
    return ":".join([kind, *parts, *([extra] if extra else [])])


_ONCE_LOCK = threading.Lock()


def once_per(owner: Any, key: Hashable, build: Callable[[], T]) -> T:
    """``build()`` once per ``owner`` object and ``key``; the result is kept on the owner and goes with it."""
    store = owner.__dict__.get("_derived_once")
    if store is None:
        with _ONCE_LOCK:
            store = owner.__dict__.setdefault("_derived_once", {})
    if key not in store:
        value = build()
        store.setdefault(key, value)
    return store[key]


Arrays = dict[str, np.ndarray]
DISK_FORMAT = 1  # the file layout's version: files of another layout are never read
_KEY = "__key__"


class DiskCache:
    """Arrays derived from meshes, one ``.npz`` file per key under ``root`` (no pickles: ``allow_pickle=False``),
    shared by the processes that use the folder and kept across restarts.

    Writers write a temporary file and rename it into place, so readers see a whole file or none, whatever number of
    workers write at once (two that build the same key both write it; the last rename wins). A file that does not
    load or holds another key is deleted and rebuilt. The folder is kept under ``max_bytes``: after each write the
    least recently used files go (a hit touches its file). Keys carry their producer's version (see the callers), so
    a changed build never reads an older file."""

    def __init__(self, root: str | Path, max_bytes: int = 2 << 30) -> None:
        self.root = Path(root)
        self.max_bytes = int(max_bytes)
        self.hits = 0
        self.misses = 0
        self.failures = 0

    def path(self, kind: str, key: str) -> Path:
        """Where the arrays of ``key`` live: ``root/v<format>/<kind>/<digest>.npz``."""
        digest = hashlib.blake2b(key.encode(), digest_size=20).hexdigest()
        return self.root / f"v{DISK_FORMAT}" / kind / f"{digest}.npz"

    def load(self, kind: str, key: str) -> Arrays | None:
        """The stored arrays of ``key``, or None (missing, partial, corrupt or another key's: then deleted)."""
        path = self.path(kind, key)
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {name: npz[name] for name in npz.files}
            if str(arrays.pop(_KEY, "")) != key:
                raise ValueError("the file holds another key")
        except FileNotFoundError:
            return None
        except Exception as exc:  # a truncated or garbled file raises anything from EOFError to zipfile's errors
            self.failures += 1
            log.warning("cache file %s unreadable (%s: %s); rebuilding it", path, type(exc).__name__, exc)
            with contextlib.suppress(OSError):
                path.unlink()
            return None
        with contextlib.suppress(OSError):
            os.utime(path)  # least recently used = oldest modification time
        return arrays

    def store(self, kind: str, key: str, arrays: Arrays) -> None:
        """Write the arrays of ``key`` (atomically), then trim the folder to ``max_bytes``; never raises."""
        path = self.path(kind, key)
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=path.parent, prefix=".", suffix=".tmp", delete=False) as f:
                tmp = f.name
                np.savez(f, **arrays, **{_KEY: np.array(key)})
            os.replace(tmp, path)
            tmp = None
            self.trim()
        except OSError as exc:
            log.warning("could not write cache file %s: %s", path, exc)
        finally:
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)

    def trim(self, stale_tmp_s: float = 3600.0) -> int:
        """Delete least recently used files until the folder holds at most ``max_bytes`` (files of other layouts
        first, then by age), and temporary files a crashed writer left; returns the bytes deleted."""
        files = []
        now = time.time()
        for p in self.root.rglob("*"):
            with contextlib.suppress(OSError):
                st = p.stat()
                if not p.is_file():
                    continue
                if p.suffix == ".tmp":
                    if now - st.st_mtime > stale_tmp_s:
                        p.unlink()
                    continue
                current = p.parent.parent.name == f"v{DISK_FORMAT}"
                files.append((current, st.st_mtime, st.st_size, p))
        total = sum(f[2] for f in files)
        freed = 0
        for _, _, size, p in sorted(files):
            if total - freed <= self.max_bytes:
                break
            with contextlib.suppress(OSError):
                p.unlink()
                freed += size
        return freed

    def get_or_build(self, kind: str, key: str, build: Callable[[], T], encode: Callable[[T], Arrays],
                     decode: Callable[[Arrays], T]) -> tuple[T, bool]:
        """The value of ``key`` decoded from its file and True, or ``build()``'s (encoded and stored) and False."""
        arrays = self.load(kind, key)
        if arrays is not None:
            try:
                value = decode(arrays)
                self.hits += 1
                return value, True
            except (KeyError, ValueError, TypeError) as exc:
                self.failures += 1
                log.warning("cache file %s does not decode (%s); rebuilding it", self.path(kind, key), exc)
        self.misses += 1
        value = build()
        self.store(kind, key, encode(value))
        return value, False


def on_disk(store: DiskCache | None, kind: str, key: str, build: Callable[[], T], encode: Callable[[T], Arrays],
            decode: Callable[[Arrays], T]) -> T:
    """``build()`` through ``store`` when there is one (:meth:`DiskCache.get_or_build`), else just ``build()``."""
    if store is None:
        return build()
    return store.get_or_build(kind, key, build, encode, decode)[0]
