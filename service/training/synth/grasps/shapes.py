"""The four canonical grasp types the synthesiser starts from (power wrap, precision pinch, tripod, lateral): open
pre-shape, closed target, the fingers that must reach the object, where the object is aimed in the hand, and the
widest span each can close on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.training.synth.grasps.fingers import LONG_FINGERS, N_PARAMS


def _shape(fingers: dict[str, tuple[float, float, float, float]]) -> np.ndarray:
    """Finger parameters [20] from four values per named finger (the rest zero)."""
    p = np.zeros(N_PARAMS)
    for f, vals in fingers.items():
        base = LONG_FINGERS.index(f) * 4 if f != "thumb" else 16
        p[base:base + 4] = vals
    return p


@dataclass(frozen=True)
class CanonicalShape:
    """A grasp type: open pre-shape, closed target, the fingers that must reach the object, the spot (in the
    hand) the object is aimed at ("palm" or "pinch": between thumb tip and index tip) and its stand-off."""

    name: str
    open: np.ndarray
    closed: np.ndarray
    active: tuple[str, ...]
    centre: str
    palm_contact: bool


SHAPES: tuple[CanonicalShape, ...] = (
    CanonicalShape(
        "power",
        _shape({f: (0.15, 0.0, 0.15, 0.1) for f in LONG_FINGERS} | {"thumb": (-0.4, 0.4, -0.2, 0.0)}),
        _shape({f: (1.5, 0.0, 1.8, 1.2) for f in LONG_FINGERS} | {"thumb": (0.2, 1.3, 0.5, 0.9)}),
        ("thumb", "index", "middle", "ring", "pinky"), "palm", True),
    CanonicalShape(
        "pinch",
        _shape({"index": (0.3, 0.05, 0.25, 0.1), "middle": (0.3, -0.05, 0.25, 0.1),
                "ring": (0.9, 0.0, 1.3, 0.9), "pinky": (1.0, 0.0, 1.4, 1.0), "thumb": (-0.3, 1.0, -0.2, 0.0)}),
        _shape({"index": (1.1, 0.05, 0.9, 0.4), "middle": (1.1, -0.05, 0.9, 0.4),
                "ring": (1.2, 0.0, 1.5, 1.0), "pinky": (1.3, 0.0, 1.5, 1.0), "thumb": (-0.1, 1.3, 0.3, 0.6)}),
        ("thumb", "index", "middle"), "pinch", False),
    CanonicalShape(
        "tripod",
        _shape({"index": (0.35, 0.15, 0.35, 0.2), "middle": (0.4, -0.1, 0.4, 0.2),
                "ring": (0.6, -0.2, 0.7, 0.4), "pinky": (0.7, -0.25, 0.8, 0.5), "thumb": (-0.3, 1.1, -0.2, 0.0)}),
        _shape({"index": (1.2, 0.15, 1.2, 0.8), "middle": (1.2, -0.1, 1.2, 0.8),
                "ring": (1.3, -0.2, 1.4, 0.9), "pinky": (1.4, -0.25, 1.4, 0.9), "thumb": (0.0, 1.3, 0.3, 0.7)}),
        ("thumb", "index", "middle"), "pinch", False),
    CanonicalShape(
        "lateral",
        _shape({"index": (0.5, 0.0, 0.8, 0.4), "middle": (0.6, 0.0, 0.9, 0.5), "ring": (0.7, 0.0, 1.0, 0.6),
                "pinky": (0.8, 0.0, 1.1, 0.7), "thumb": (-0.4, 0.2, -0.2, 0.0)}),
        _shape({"index": (1.3, 0.0, 1.6, 1.0), "middle": (1.4, 0.0, 1.7, 1.1), "ring": (1.5, 0.0, 1.8, 1.1),
                "pinky": (1.5, 0.0, 1.8, 1.1), "thumb": (0.4, 0.7, 0.6, 0.8)}),
        ("thumb", "index", "middle"), "palm", False),
)
SHAPE_NAMES = tuple(s.name for s in SHAPES)
# widest object span (m) between the thumb and the fingers that each shape can close on
APERTURE = {"power": 0.09, "pinch": 0.07, "tripod": 0.07, "lateral": 0.05}
