"""The FLEX-like baseline of ``eval wholebody``'s sample-efficiency comparison: no ReachingField and no direction
control; random initialisations, each optimised, the best kept (FLEX's best-of selection)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from service.core.wholebody.guides import CANDIDATES_PER_SAMPLE, Guides, candidate_grasps
from service.core.wholebody.pipeline import (
    Progress,
    WholeBodyResult,
    WholeBodyRun,
    check_request,
)
from service.core.wholebody.profiles import Profile, get_profile

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from service.core.bundle import ModelBundle


def random_directions(n: int, rng: np.random.Generator, elevation_deg: tuple[float, float] = (-30.0, 45.0)
                      ) -> np.ndarray:
    """Unit directions with uniform azimuth and elevation in ``elevation_deg`` (FLEX-like initialisation)."""
    az = rng.uniform(0.0, 2 * np.pi, n)
    el = np.radians(rng.uniform(*elevation_deg, n))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)


def synthesize_flex_like(bundle: ModelBundle, object_mesh: trimesh.Trimesh, receptacle_mesh: trimesh.Trimesh,
                         hand: str, *, num_samples: int = 1, seed: int = 0, gender: str = "neutral",
                         betas: ArrayLike | None = None,
                         profile: str | Profile = "fast", max_iterations: int | None = None,
                         obstacles: Sequence[trimesh.Trimesh] = (), progress: Progress | None = None,
                         initialisations: int = CANDIDATES_PER_SAMPLE, refine: bool = True) -> WholeBodyResult:
    """For each result, ``initialisations`` random directions; guiding hands from the non-controllable
    ``cgrasp_baseline``; CReach bodies for the side each hand actually comes from (−palm direction); all are
    optimised and the one with the lowest final objective is kept."""
    check_request(hand, num_samples)
    prof = get_profile(profile).capped(max_iterations)
    run = WholeBodyRun(bundle, object_mesh, hand, progress)
    run.timings["reaching_field"] = 0.0
    sc = run.load_scene(receptacle_mesh, obstacles)
    run.report("grasp", 0, 1)
    t0 = time.perf_counter()
    m = num_samples * initialisations
    rng = np.random.default_rng(seed)
    grasps = candidate_grasps(bundle, object_mesh, random_directions(m, rng), hand, seed, "cgrasp_baseline", refine,
                              sc.field)
    dirs = -np.asarray(grasps.palm_direction, dtype=np.float64)
    dirs[:, 2] = np.clip(dirs[:, 2], -0.95, 0.95)  # CReach needs a facing direction
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hor = dirs * [1.0, 1.0, 0.0]
    hor /= np.linalg.norm(hor, axis=1, keepdims=True)
    info = [{"candidate": 0, "candidates": 1, "direction_error_deg": float(e), **grasps.metrics[i]}
            for i, e in enumerate(grasps.direction_error_deg)]
    run.timings["grasp"] = time.perf_counter() - t0
    run.report("grasp", 1, 1)
    bodies = run.reach_and_optimise(Guides.of(grasps, np.arange(m), dirs, hor, info), gender, betas, prof, seed)
    loss = bodies.optimisation.final_loss
    keep = np.array([g * initialisations + int(np.argmin(loss[g * initialisations:(g + 1) * initialisations]))
                     for g in range(num_samples)])
    return run.result(bodies.take(keep), prof.name, seed, {"initialisations": initialisations})
