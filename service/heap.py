"""Garbage-collector settings for a long-running process that has loaded its models (the API, a job worker).

The startup heap lives as long as the process, so it is frozen (full passes no longer walk it), and the young
threshold is raised so that the nested lists of a large mesh request do not set off dozens of collections.
Figures: ``docs/decisions/gc-freeze.md``.
"""

from __future__ import annotations

import gc

YOUNG_THRESHOLD = 20_000


def freeze_startup_heap() -> tuple[int, int, int]:
    """Freeze what is allocated so far and raise the young generation's threshold; returns the previous thresholds
    for :func:`thaw`."""
    previous = gc.get_threshold()
    gc.freeze()
    gc.set_threshold(YOUNG_THRESHOLD, previous[1], previous[2])
    return previous


def thaw(previous: tuple[int, int, int]) -> None:
    """Undo :func:`freeze_startup_heap` (at shutdown)."""
    gc.set_threshold(*previous)
    gc.unfreeze()
