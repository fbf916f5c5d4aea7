"""One batch end to end: sample the candidates, solve, verify, keep the best few per target (distinct styles first)
and add each kept right reach's mirror."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from service.training.synth.reaches.checks import verify
from service.training.synth.reaches.config import HEIGHT_BANDS, STYLES, ReachSynthConfig, height_band
from service.training.synth.reaches.records import RECORD_FIELDS, make_condition, mirror_records
from service.training.synth.reaches.solver import Solver
from service.training.synth.reaches.starts import sample_batch


def synthesise_batch(rng: np.random.Generator, cfg: ReachSynthConfig, target_offset: int = 0,
                     callback: Callable | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Sample, solve, verify, select and mirror one batch. Returns (records, stats); records hold right reaches
    then their mirrors."""
    t0 = time.perf_counter()
    batch = sample_batch(rng, cfg)
    solver = Solver(batch, cfg)
    go, bp, tr, total, L = solver.solve(callback=callback)
    t_solve = time.perf_counter() - t0
    n = len(batch.height)
    fullpose = np.zeros((n, 165))
    fullpose[:, :3] = go.double().numpy()
    fullpose[:, 3:66] = bp.double().numpy().reshape(n, 63)
    fullpose[:, 75:165] = batch.hand_pose
    transl = tr.double().numpy()
    # only candidates the solver's own (exact-skinning) figures call close are posed and checked with smplx
    pre = ((L["wrist"].sqrt().numpy() <= 1.5 * cfg.wrist_tol_m)
           & (L["dir"].numpy() <= (2 * math.sin(math.radians(1.5 * cfg.direction_tol_deg) / 2)) ** 2))
    metrics, dirs, checks = verify(batch, fullpose, transl, pre, cfg)
    ok = np.logical_and.reduce(list(checks.values()))
    # keep the best few passing starts per target, distinct styles first
    score = total.double().numpy()
    keep = []
    for t in np.unique(batch.target):
        cand = np.nonzero((batch.target == t) & ok)[0]
        cand = cand[np.argsort(score[cand], kind="stable")]
        chosen, seen = [], set()
        for c in cand:
            if batch.style[c] not in seen:
                chosen.append(c)
                seen.add(batch.style[c])
        for c in cand:
            if c not in chosen:
                chosen.append(c)
        keep.extend(chosen[: cfg.keep_per_target])
    keep = np.array(sorted(keep), dtype=int)
    wrist = np.stack([metrics["wrist_x"], metrics["height"], metrics["wrist_z"]], 1)
    rec = {
        "fullpose": fullpose[keep].astype(np.float32),
        "transl": transl[keep].astype(np.float32),
        "transl_rel": (transl[keep] - wrist[keep]).astype(np.float32),
        "wrist": wrist[keep].astype(np.float32),
        "height": metrics["height"][keep].astype(np.float32),
        "direction": dirs[keep].astype(np.float32),
        "betas": batch.betas[keep].astype(np.float32),
        "gender": batch.gender[keep].astype(np.int8),
        "grasp_type": np.zeros(len(keep), dtype=np.int8),
        "target_height": batch.height[keep].astype(np.float32),
        "target_direction": batch.direction[keep].astype(np.float32),
        "wrist_error": metrics["wrist_error"][keep].astype(np.float32),
        "direction_error_deg": metrics["direction_error_deg"][keep].astype(np.float32),
        "com_margin": metrics["com_margin"][keep].astype(np.float32),
        "gaze_error_deg": metrics["gaze_error_deg"][keep].astype(np.float32),
        "style": batch.style[keep].astype(np.int8),
        "arm_style": batch.arm_style[keep].astype(np.int8),
        "target_id": (batch.target[keep] + target_offset).astype(np.int64),
        "reach_id": (keep + target_offset * cfg.starts_per_target).astype(np.int64),
    }
    rec["condition"] = make_condition(rec["height"], rec["direction"], rec["betas"], rec["grasp_type"])
    left = mirror_records(rec)
    both = {k: np.concatenate([rec[k], left[k]]) for k in RECORD_FIELDS}
    fails = {"solver": int((~pre).sum()), **{k: int((pre & ~v).sum()) for k, v in checks.items()}}
    stats = {
        "metrics": metrics, "checks": checks, "pre": pre, "style_of": batch.style,
        "candidates": n, "passed": int(ok.sum()), "kept_right": len(keep), "targets": cfg.targets_per_batch,
        "targets_with_reach": len(np.unique(batch.target[keep])), "fail_counts": fails,
        "solve_s": t_solve, "total_s": time.perf_counter() - t0,
        "passed_by_style": {s: int((ok & (batch.style == i)).sum()) for i, s in enumerate(STYLES)},
        "tried_by_style": {s: int((batch.style == i).sum()) for i, s in enumerate(STYLES)},
        "targets_by_band": np.bincount(height_band(batch.height[::cfg.starts_per_target]),
                                       minlength=len(HEIGHT_BANDS)).tolist(),
        "targets_reached_by_band": np.bincount(height_band(batch.height[np.unique(batch.target[keep]) *
                                                                        cfg.starts_per_target]),
                                               minlength=len(HEIGHT_BANDS)).tolist() if len(keep) else
        [0] * len(HEIGHT_BANDS),
    }
    return both, stats
