"""File checksums for model cards, manifests and ``GET /v1/models``."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path


def sha256_file(path: str | Path) -> str:
    """sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@lru_cache(maxsize=256)
def _cached(path: str, size: int, mtime_ns: int) -> str:
    return sha256_file(path)


def cached_sha256_file(path: str | Path) -> str:
    """:func:`sha256_file`, computed once per process for each (path, size, mtime)."""
    st = Path(path).stat()
    return _cached(str(path), st.st_size, st.st_mtime_ns)
