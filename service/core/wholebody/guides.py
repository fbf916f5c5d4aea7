"""The guiding hands: CGrasp candidates for each reaching direction, their figures, and the ranking that picks one."""

from __future__ import annotations

import numpy as np
import torch

from service.core import metrics as metrics_mod
from service.core.errors import CoreError

CANDIDATES_PER_SAMPLE = 8


def rank_candidates(touching: np.ndarray, inside_receptacle: np.ndarray, penetration_pct: np.ndarray,
                    direction_error_deg: np.ndarray) -> np.ndarray:
    """Order of candidates, best first: touching the object, then fewest vertices in the receptacle, then the
    least hand–object penetration (in whole percent: near-equal ones count as equal), then the smallest
    palm-direction error."""
    return np.lexsort((np.asarray(direction_error_deg), np.floor(np.asarray(penetration_pct)),
                       np.asarray(inside_receptacle), ~np.asarray(touching, dtype=bool)))


def choose_guides(grasps, receptacle_field, n: int, k: int, every: bool = False) -> tuple[np.ndarray, list[dict]]:
    """The best of each consecutive group of ``k`` candidates of a GraspSet (n groups) → indices, ranking info.
    With ``every``, all n·k candidates, the info's ``chosen`` marking each group's best."""
    v = torch.as_tensor(grasps.vertices, dtype=torch.float32)
    with torch.no_grad():
        inside = (receptacle_field(v) < -0.001).sum(-1).numpy() if receptacle_field is not None else np.zeros(len(v))
    contact = np.array([m.get("contact_ratio", 0.0) for m in grasps.metrics])
    pen = np.array([m.get("penetration_pct", 0.0) for m in grasps.metrics])
    err = np.asarray(grasps.direction_error_deg)
    best = []
    for i in range(n):
        sl = slice(i * k, (i + 1) * k)
        best.append(i * k + int(rank_candidates(contact[sl] > 0, inside[sl], pen[sl], err[sl])[0]))
    chosen = np.arange(n * k) if every else np.asarray(best)
    info = [{"candidate": int(j % k), "candidates": k, "direction_error_deg": float(err[j]),
             "receptacle_vertices_inside": int(inside[j]), **({"chosen": j in best} if every else {}),
             **grasps.metrics[j]} for j in chosen]
    return chosen, info


def candidate_grasps(bundle, object_mesh, dirs: np.ndarray, hand: str, seed: int, network: str, refine: bool, field_):
    from service.core.grasp.pipeline import generate_grasps, prepare_object

    try:
        grasps = generate_grasps(bundle, object_mesh, dirs, hand, seed=seed, refine=refine, polish=True,
                                 network=network, receptacle_sdf=field_, with_metrics=False)
    except ValueError as exc:
        raise CoreError(str(exc), field="object") from exc
    # contact and penetration of every candidate (the depth metrics of generate_grasps are not needed here)
    gobj, _ = prepare_object(bundle, object_mesh)
    v = np.asarray(grasps.vertices)
    sd = gobj.signed_distance(v.reshape(-1, 3), max_distance=0.02).reshape(v.shape[:2])
    grasps.metrics = [{"contact_ratio": metrics_mod.contact_ratio(d), "penetration_pct":
                       metrics_mod.penetration_percentage(d), "max_depth_mm": metrics_mod.max_penetration_depth_mm(d)}
                      for d in sd]
    return grasps
