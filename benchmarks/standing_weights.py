"""The whole-body eval's fast rows with stage 1's weights or the standing terms' constants overridden: how the
standing terms were chosen (docs/decisions/wholebody-balance.md).

    python benchmarks/standing_weights.py [key=value ...]

``key`` is a term of ``WEIGHTS_STANDING`` or ``WEIGHTS_STAGE1`` (its weight) or a constant of
``service/core/wholebody/balance.py`` (e.g. ``LEAN_FREE_RAD=0.4887``). Prints the eval's tables (12 spots × 2 samples,
fast profile) and the mean knee flexion per object-height band. ``CONFIGS`` sets the number of spots, ``PREVIEW`` a
PNG path for the eval's grid.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from service.core.wholebody import balance, objective
from service.training.eval import wholebody


def override(key: str, value: float) -> None:
    """Set one weight or constant for this process."""
    for table in (objective.WEIGHTS_STANDING, objective.WEIGHTS_STAGE1):
        if key in table:
            table[key] = value
            return
    if not hasattr(balance, key):
        raise SystemExit(f"unknown weight or constant {key!r}")
    setattr(balance, key, value)


def knee_flexion(results: dict) -> dict[str, float]:
    """Mean knee flexion (degrees, the knees' axis-angle norms) per object-height band."""
    bands: dict[str, list[float]] = {}
    for (i, _), samples in results["samples"].items():
        h = float(results["spots"][i].object.vertices[:, 2].mean())
        band = "< 0.6 m" if h < 0.6 else ("0.6–1.2 m" if h < 1.2 else "> 1.2 m")
        for s in samples:
            knees = np.asarray(s.smplx["body_pose"]).reshape(21, 3)[[3, 4]]
            bands.setdefault(band, []).append(float(np.degrees(np.linalg.norm(knees, axis=1)).mean()))
    return {k: round(float(np.mean(v)), 1) for k, v in sorted(bands.items())}


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        k, v = arg.split("=")
        override(k, float(v))
    res = wholebody.run(profiles=("fast",), n_configs=int(os.environ.get("CONFIGS", 12)), samples=2,
                        log=lambda *a: None)
    print(" ".join(sys.argv[1:]) or "defaults")
    print(wholebody.format_table(res))
    print("knee flexion °:", knee_flexion(res))
    if os.environ.get("PREVIEW"):  # the eval's grid: each spot's first sample
        from pathlib import Path

        print(wholebody.render_grid(res, Path(os.environ["PREVIEW"])))
