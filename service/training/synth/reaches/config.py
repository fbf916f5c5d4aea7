"""What the reach synthesiser is asked for: its settings, and the tables of genders, target heights and styles."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NUM_BODY = 22  # pelvis + 21 body joints: the optimised ones
GENDERS = ("female", "male")  # gender code 0 / 1, as in CReach's data (1 male, 0 female)
HEIGHT_RANGE = (0.05, 2.0)
HEIGHT_BANDS = ((0.05, 0.4, "floor"), (0.4, 0.8, "low"), (0.8, 1.3, "middle"), (1.3, 1.7, "high"),
                (1.7, 2.0001, "overhead"))

STYLES = ("stand", "stretch", "tiptoe", "stoop", "squat", "kneel_one", "kneel_two", "lunge")
ARM_STYLES = ("hang", "bent", "forward", "balance", "thigh")


def height_band(h: np.ndarray | float) -> np.ndarray:
    """Index into HEIGHT_BANDS of each height."""
    edges = np.array([b[1] for b in HEIGHT_BANDS[:-1]])
    return np.searchsorted(edges, np.asarray(h), side="right")


@dataclass
class ReachSynthConfig:
    """Settings of the reach synthesiser: batch sizes, the solver's iterations and rate, the acceptance tolerances."""

    targets_per_batch: int = 24
    starts_per_target: int = 5
    keep_per_target: int = 3
    iterations: int = 120
    lr: float = 0.03
    betas_clip: float = 2.0
    wrist_tol_m: float = 0.01
    direction_tol_deg: float = 3.0
    gaze_tol_deg: float = 40.0
    limit_tol_rad: float = 0.05
    floor_contact_m: float = 0.015   # vertices this close to the floor support the body
    com_margin_m: float = 0.02       # the centre of mass must lie this far inside the support polygon (the committed
    # datasets/reaches: 0.0)
    max_lean_deg: float = 75.0       # the trunk may lean this far from the vertical (datasets/reaches: no limit, 180)
    torso_clearance_m: float = 0.0   # arm points may not enter the shrunk torso capsules
    threads: int = 1
    com_refresh: tuple[float, ...] = (0.5, 0.8)  # fractions of the iterations at which the COM correction updates
    # When on, a kneeling style is accepted only with its kneeling knee within ``kneel_contact_m`` of the floor; off,
    # as the committed datasets/reaches were made (docs/decisions/reach-kneel-contact.md).
    require_kneel_contact: bool = False
    kneel_contact_m: float = 0.03
