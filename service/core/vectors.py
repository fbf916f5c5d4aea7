"""Unit vectors."""

from __future__ import annotations

import numpy as np


def unit(x: np.ndarray) -> np.ndarray:
    """``x`` [..., 3] scaled to unit length along its last axis (the caller passes non-zero vectors)."""
    return x / np.linalg.norm(x, axis=-1, keepdims=True)
