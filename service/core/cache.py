"""Caches of derived data, in one place: an LRU of things built from request meshes, keyed by their content, and
data derived once per object (a hand model's compiled arrays, an object's grids) that lives as long as the object.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

import numpy as np
import trimesh

from service.core.geometry.mesh import content_hash

T = TypeVar("T")


class LRUCache(Generic[T]):
    """Thread-safe least-recently-used cache by string key; ``maxsize`` 0 disables caching."""

    def __init__(self, maxsize: int = 32) -> None:
        self.maxsize = maxsize
        self._items: OrderedDict[str, T] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get_or_build(self, key: str, build: Callable[[], T]) -> tuple[T, bool]:
        """The cached value for ``key`` and True, or ``build()``'s (stored) and False. Builds run outside the lock,
        so two threads may build the same key at once; the later one is kept."""
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return value, True
            self.misses += 1
        value = build()
        if self.maxsize > 0:
            with self._lock:
                self._items[key] = value
                self._items.move_to_end(key)
                while len(self._items) > self.maxsize:
                    self._items.popitem(last=False)
        return value, False

    def get(self, key: str, build: Callable[[], T]) -> T:
        """:meth:`get_or_build` without the hit flag."""
        return self.get_or_build(key, build)[0]

    def __len__(self) -> int:
        return len(self._items)


def mesh_key(kind: str, *meshes: trimesh.Trimesh, extra: str = "") -> str:
    """Cache key of data of ``kind`` derived from these meshes: their content hashes (and ``extra``)."""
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
