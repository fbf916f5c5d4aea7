"""Garbage-collector settings for a long-running process that has loaded its models (the API, a job worker).

* The startup heap (imports, networks, body models: some 250k objects) lives as long as the process: frozen, the
  collector's full passes no longer walk it (150–220 ms each here, which parsing a large mesh request triggered about
  once per request).
* A request's mesh arrives as nested lists, some 25k containers for a 15k-face object: with the default young
  threshold (700) that is about 60 young and 5 middle collections per request, 12–18 ms of collector time per
  ``/v1/grasp`` call measured here; with 20,000, two young collections and 3–5 ms. The lists are freed with the
  request, so little waits for the collector longer.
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
