"""``grasp-service eval cgrasp --set real``: the default grasp request (CGrasp + RefineNet + polish) on the
real-object set (:mod:`~service.training.eval.real_objects`), per object and overall, beside the procedural held-out
families and the training families' unseen test instances under the same protocol, with both hands. The third set
says whether a figure of the real set is the shape class's (solid or thin-walled) or the generalisation's: the
held-out families are all thin-walled.

Protocol: every object upright at the origin as shipped; approach directions: the negated centres of a spherical
k-means (``directions`` of them) of the train grasps' palm directions, as ``eval cgrasp``; one grasp per direction,
hand and object, seeded. Figures (DESIGN §7): direction error, contact ratio, penetration %, max depth, the share of
grasps whose hand touches the object (a vertex within the contact threshold), and diversity (per object and hand,
wrist and palm direction aligned, roll free; averaged).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from service.core import metrics
from service.core import render as render_mod
from service.core.grasp.hand import hand_spec
from service.core.grasp.object import prepare_object
from service.core.grasp.pipeline import generate_grasps, grasp_metrics
from service.core.grasp.polish import PolishConfig
from service.procedural.objects import CATALOGUES, DEFAULT_TEST_FAMILIES, LISTING_CATALOGUE, ProceduralObject
from service.training.eval.cgrasp import checkpoint_shas, palm_direction_centres, test_objects, wrist_and_rotation
from service.training.eval.real_objects import DEFAULT_DIR, load_real_objects

if TYPE_CHECKING:
    import trimesh

    from service.core.bundle import ModelBundle

HANDS = ("right", "left")
SETS = ("real", "procedural", "training_families")
SET_TITLES = {"real": "real objects", "procedural": "procedural held-out",
              "training_families": "training families, unseen instances"}
FAMILY_POOL = 40  # objects listed per training family: about 10 % are test instances (two of most, one cone)
FIGURES = ("direction_error_deg", "contact_ratio", "penetration_pct", "max_depth_mm", "touching")


@dataclass
class ObjectResult:
    """The grasps of one object, both hands."""

    name: str
    category: str
    figures: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in FIGURES})
    diversity_cm: list[float] = field(default_factory=list)
    preview: tuple | None = None

    def summary(self) -> dict:
        out = {k: float(np.mean(v)) for k, v in self.figures.items()}
        out["diversity_cm"] = float(np.mean(self.diversity_cm))
        out["grasps"] = len(self.figures["contact_ratio"])
        return {"category": self.category, **out}


def overall(results: list[ObjectResult]) -> dict:
    """Means over every grasp (diversity: over objects and hands), with the direction error's median and p90."""
    pooled = {k: np.concatenate([r.figures[k] for r in results]) for k in FIGURES}
    out = {k: float(v.mean()) for k, v in pooled.items()}
    out["direction_error"] = metrics.summarize(pooled["direction_error_deg"].tolist())
    out["diversity_cm"] = float(np.mean([d for r in results for d in r.diversity_cm]))
    out["grasps"] = len(pooled["contact_ratio"])
    out["objects"] = len(results)
    return out


def evaluate_object(bundle: ModelBundle, name: str, category: str, mesh: trimesh.Trimesh, approach: np.ndarray,
                    seed: int, polish_config: PolishConfig | None = None) -> ObjectResult:
    """One grasp per approach direction and hand: the default request, or its polish with ``polish_config``."""
    spec = hand_spec(bundle)
    prepared, _ = prepare_object(bundle, mesh)
    res = ObjectResult(name, category)
    for h, hand in enumerate(HANDS):
        gs = generate_grasps(bundle, mesh, approach, hand, seed=seed + 1000 * h, with_metrics=False,
                             polish_config=polish_config)
        met = grasp_metrics(prepared, gs.vertices, approach)
        contact = np.array([m["contact_ratio"] for m in met])
        res.figures["direction_error_deg"] += gs.direction_error_deg.tolist()
        res.figures["contact_ratio"] += contact.tolist()
        res.figures["penetration_pct"] += [m["penetration_pct"] for m in met]
        res.figures["max_depth_mm"] += [m["max_depth_mm"] for m in met]
        res.figures["touching"] += (contact > 0).astype(float).tolist()
        wrist, _ = wrist_and_rotation(spec, gs.mano)
        frames = metrics.palm_direction_frames(gs.palm_direction)
        res.diversity_cm.append(metrics.pose_diversity_cm(gs.vertices, wrist, frames))
        if hand == "right":
            median = int(np.argsort(contact)[len(contact) // 2])
            res.preview = (mesh, gs.vertices[median], gs.faces)
    return res


def run_real_eval(bundle: ModelBundle, *, directions: int = 24, seed: int = 0, per_family: int = 2,
                  real_dir: Path = DEFAULT_DIR, grasp_dir: str | Path = "datasets/grasps",
                  preview: str | Path | None = None, progress: bool = True,
                  polish_config: PolishConfig | None = None, sets_to_run: tuple[str, ...] = SETS) -> dict:
    """The report: per object and overall on the real set, the procedural held-out families and the training
    families' test instances (``sets_to_run``, each ``per_family`` per family), with the default polish or
    ``polish_config``."""
    t_start = time.perf_counter()
    real = load_real_objects(real_dir) if "real" in sets_to_run else []
    approach = -palm_direction_centres(grasp_dir, directions, seed)
    procedural = test_objects(per_family) if "procedural" in sets_to_run else []
    seen = training_family_objects(per_family) if "training_families" in sets_to_run else []
    # each object's seed follows its place in its own set, so a run of one set gives that set's figures
    jobs: list[tuple[str, int, str, str, trimesh.Trimesh]] = \
        [("real", i, o.name, o.category, o.mesh) for i, o in enumerate(real)] + \
        [("procedural", 1000 + i, o.spec.object_id, o.spec.family, o.mesh) for i, o in enumerate(procedural)] + \
        [("training_families", 2000 + i, o.spec.object_id, o.spec.family, o.mesh) for i, o in enumerate(seen)]
    sets: dict[str, list[ObjectResult]] = {k: [] for k in SETS}
    t_grasps = 0.0
    for which, place, name, category, mesh in tqdm(jobs, desc="eval cgrasp --set real", disable=not progress):
        t0 = time.perf_counter()
        sets[which].append(evaluate_object(bundle, name, category, mesh, approach, seed + 100_000 * place,
                                           polish_config))
        t_grasps += time.perf_counter() - t0
    report = {
        "what": "the default grasp request (CGrasp + RefineNet + polish) on the real-object set, the procedural "
                "held-out families and the training families' unseen test instances, both hands, one grasp per "
                "direction",
        "directions": len(approach), "hands": list(HANDS), "seed": seed, "checkpoints": checkpoint_shas(bundle),
        "real_set": [o.entry for o in real], "torch_threads": torch.get_num_threads(),
        "sets": {k: {"overall": overall(v), "objects": {r.name: r.summary() for r in v}}
                 for k, v in sets.items() if v},
        "wall_s": time.perf_counter() - t_start, "grasp_and_metrics_s": t_grasps,
    }
    if preview is not None and sets["real"]:
        write_preview_grid([r.preview for r in sets["real"]], [r.name for r in sets["real"]], preview)
        report["preview"] = str(preview)
    return report


def training_family_objects(per_family: int = 2) -> list[ProceduralObject]:
    """The first ``per_family`` test instances of each family CGrasp was trained on (the held-out families left out):
    shapes of a kind it has seen, instances it has not."""
    trained = [f for f in CATALOGUES[LISTING_CATALOGUE] if f not in DEFAULT_TEST_FAMILIES]
    return test_objects(per_family, trained, pool=FAMILY_POOL)


def write_preview_grid(items: list, names: list[str], path: str | Path, size: int = 200, ncol: int = 6) -> None:
    """One tile per object: its right-hand grasp of median contact, seen from the front right and from the side."""
    tiles = [render_mod.render_views(render_mod.scene_items(object=mesh, hands=[(v, f)]), up="z", size=size,
                                     views=("front_right", "left")) for mesh, v, f in items]
    grid = render_mod.tile_grid(tiles, ncol)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(render_mod.encode_png(grid))


def format_real_tables(report: dict) -> str:
    """The overall table (the sets side by side) and the per-object table."""
    sets = report["sets"]
    shown = [k for k in SETS if k in sets]
    lines = ["| | " + " | ".join(SET_TITLES[k] for k in shown) + " |", "|---|" + "---|" * len(shown)]
    o = {k: sets[k]["overall"] for k in shown}

    def row(label: str, fn: Callable[[dict], str]) -> None:
        lines.append(f"| {label} | " + " | ".join(fn(o[k]) for k in shown) + " |")

    row("objects / grasps", lambda c: f"{c['objects']} / {c['grasps']}")
    row("direction error ° mean / median / p90", lambda c: "{:.2f} / {:.2f} / {:.2f}".format(
        c["direction_error"]["mean"], c["direction_error"]["median"], c["direction_error"]["p90"]))
    row("contact ratio", lambda c: f"{c['contact_ratio']:.3f}")
    row("penetration %", lambda c: f"{c['penetration_pct']:.2f}")
    row("max depth mm", lambda c: f"{c['max_depth_mm']:.2f}")
    row("grasps touching the object", lambda c: f"{100 * c['touching']:.1f} %")
    row("diversity cm", lambda c: f"{c['diversity_cm']:.2f}")
    lines += ["", "| set | object | category | contact | penetration % | max depth mm | direction ° | touching | "
                  "diversity cm |", "|---|---|---|---|---|---|---|---|---|"]
    for which in shown:
        for name, r in sets[which]["objects"].items():
            lines.append(f"| {which} | {name} | {r['category']} | {r['contact_ratio']:.3f} | "
                         f"{r['penetration_pct']:.2f} | {r['max_depth_mm']:.2f} | {r['direction_error_deg']:.2f} | "
                         f"{100 * r['touching']:.0f} % | {r['diversity_cm']:.2f} |")
    return "\n".join(lines)
