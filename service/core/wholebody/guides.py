"""The guiding hands: CGrasp candidates for each reaching direction, their figures, and the ranking that picks one."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
import trimesh

from service.core import metrics as metrics_mod
from service.core.errors import CoreError
from service.core.wholebody.surface import Field

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle
    from service.core.grasp.pipeline import GraspSet

CANDIDATES_PER_SAMPLE = 8


@dataclass
class Guides:
    """The guiding hands that bodies are optimised for, one per body, and the reaching direction each came from."""

    mano: list[dict]  # world MANO parameters with side and body_model
    vertices: np.ndarray  # [N, H, 3] world
    faces: np.ndarray
    directions: np.ndarray  # [N, 3] approach directions, object → hand
    horizontal: np.ndarray  # [N, 3] unit floor directions towards the body
    info: list[dict]  # how each was chosen: candidate, its grasp metrics, direction error

    @classmethod
    def of(cls, grasps: GraspSet, chosen: np.ndarray, directions: np.ndarray, horizontal: np.ndarray,
           info: list[dict]) -> Guides:
        """The candidates ``chosen`` of a GraspSet as guides."""
        return cls(mano=[grasps.mano[j] for j in chosen], vertices=np.asarray(grasps.vertices)[chosen],
                   faces=np.asarray(grasps.faces), directions=directions, horizontal=horizontal, info=info)

    def take(self, idx: np.ndarray) -> Guides:
        """The guides ``idx``."""
        return Guides(mano=[self.mano[j] for j in idx], vertices=self.vertices[idx], faces=self.faces,
                      directions=self.directions[idx], horizontal=self.horizontal[idx],
                      info=[self.info[j] for j in idx])

    @staticmethod
    def concat(parts: Sequence[Guides]) -> Guides:
        """The guides of ``parts`` (of one hand) in order."""
        return Guides(mano=[m for p in parts for m in p.mano], vertices=np.concatenate([p.vertices for p in parts]),
                      faces=parts[0].faces, directions=np.concatenate([p.directions for p in parts]),
                      horizontal=np.concatenate([p.horizontal for p in parts]), info=[i for p in parts for i in p.info])

    def replaced(self, rows: np.ndarray, other: Guides, src: np.ndarray) -> Guides:
        """A copy with guides ``rows`` taken from ``other``'s ``src``, their info marked ``redrawn``."""
        out = Guides.concat([self, other]).take(replacement_order(len(self.mano), rows, src))
        for i in rows:
            out.info[i] = {**out.info[i], "redrawn": True}
        return out


def replacement_order(n: int, rows: np.ndarray, src: np.ndarray) -> np.ndarray:
    """Indices into ``n`` rows followed by another set's: row i itself, except ``rows[j]`` → n + ``src[j]``."""
    order = np.arange(n)
    order[np.asarray(rows, dtype=np.int64)] = n + np.asarray(src, dtype=np.int64)
    return order


def candidate_grasps(bundle: ModelBundle, object_mesh: trimesh.Trimesh, dirs: np.ndarray, hand: str, seed: int,
                     network: str, refine: bool, receptacle_field: Field | None) -> GraspSet:
    """CGrasp hands (``network``: ``cgrasp`` or ``cgrasp_baseline``) for the directions, refined and polished
    against the object and the receptacle, each with its contact ratio, penetration and max depth."""
    from service.core.grasp.object import prepare_object
    from service.core.grasp.pipeline import generate_grasps

    try:
        grasps = generate_grasps(bundle, object_mesh, dirs, hand, seed=seed, refine=refine, polish=True,
                                 network=network, receptacle_sdf=receptacle_field, with_metrics=False)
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


def rank_candidates(touching: np.ndarray, inside_receptacle: np.ndarray, penetration_pct: np.ndarray,
                    direction_error_deg: np.ndarray) -> np.ndarray:
    """Order of candidates, best first: touching the object, then fewest vertices in the receptacle, then the
    least hand–object penetration (in whole percent: near-equal ones count as equal), then the smallest
    palm-direction error."""
    return np.lexsort((np.asarray(direction_error_deg), np.floor(np.asarray(penetration_pct)),
                       np.asarray(inside_receptacle), ~np.asarray(touching, dtype=bool)))


def vertices_in_receptacle(grasps: GraspSet, receptacle_field: Field | None) -> np.ndarray:
    """Hand vertices more than 1 mm inside the receptacle, per candidate."""
    v = torch.as_tensor(grasps.vertices, dtype=torch.float32)
    with torch.no_grad():
        return (receptacle_field(v) < -0.001).sum(-1).numpy() if receptacle_field is not None else np.zeros(len(v))


def best_of_groups(grasps: GraspSet, inside: np.ndarray, n: int, k: int) -> np.ndarray:
    """The best candidate (:func:`rank_candidates`) of each consecutive group of ``k`` (n groups)."""
    contact = np.array([m.get("contact_ratio", 0.0) for m in grasps.metrics])
    pen = np.array([m.get("penetration_pct", 0.0) for m in grasps.metrics])
    err = np.asarray(grasps.direction_error_deg)
    best = []
    for i in range(n):
        sl = slice(i * k, (i + 1) * k)
        best.append(i * k + int(rank_candidates(contact[sl] > 0, inside[sl], pen[sl], err[sl])[0]))
    return np.asarray(best)


def guide_info(grasps: GraspSet, inside: np.ndarray, j: int, k: int) -> dict:
    """What a result reports of its guide, candidate ``j`` of groups of ``k``."""
    return {"candidate": int(j % k), "candidates": k, "direction_error_deg": float(grasps.direction_error_deg[j]),
            "receptacle_vertices_inside": int(inside[j]), **grasps.metrics[j]}


def choose_guides(grasps: GraspSet, receptacle_field: Field | None, n: int, k: int) -> tuple[np.ndarray, list[dict]]:
    """The best of each consecutive group of ``k`` candidates of a GraspSet (n groups) → indices, ranking info."""
    inside = vertices_in_receptacle(grasps, receptacle_field)
    chosen = best_of_groups(grasps, inside, n, k)
    return chosen, [guide_info(grasps, inside, j, k) for j in chosen]
