"""``grasp-service eval creach``: CReach's accuracy on held-out reaches, as the paper measures it (arm-direction
error, wrist error), plus the floor, diversity and time, for the corrected bodies and the network alone.

Requests. Wrist heights and arm directions are the k-means centres of the TEST split (per arm; the left
records are the mirrors of the right ones), crossed into k × k (height, direction) pairs. In the world each pair
becomes a target at a random floor position with the direction's elevation and a random azimuth (the placement
turns the body to face any azimuth, so the network sees only height and elevation). Pairs whose combination the
test split actually contains (a reach within 0.1 m of height and 10° of elevation) form the "supported" subset;
the others are harder extrapolations (a high target with the elbow above the wrist, ...), reported separately.

Diversity: for some supported pairs, several samples each; all aligned at their reaching wrist (the requests
share one placement frame), mean pairwise vertex distance in cm (DESIGN §7).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from service.core import metrics
from service.core.bodies.joints import WRIST
from service.core.nets import creach
from service.core.reach.pipeline import reaching_bodies
from service.training.synth.reaches import HEIGHT_BANDS, load_split

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle

SUPPORT_HEIGHT_M = 0.1
SUPPORT_ELEVATION_DEG = 10.0


def _kmeans(x: np.ndarray, k: int, seed: int) -> np.ndarray:
    from scipy.cluster.vq import kmeans2

    centres, _ = kmeans2(np.asarray(x, dtype=np.float64), k, seed=seed, minit="++")
    return centres


@dataclass
class EvalRequests:
    targets: np.ndarray  # [P,3] world
    approach: np.ndarray  # [P,3] world unit
    height: np.ndarray  # [P]
    elevation_deg: np.ndarray  # [P]
    supported: np.ndarray  # [P] bool


def eval_requests(rec: dict[str, np.ndarray], side: str, k: int = 60, seed: int = 0) -> EvalRequests:
    """k × k (height, direction) pairs from the k-means centres of ``side``'s test records, placed in the world."""
    sel = rec["grasp_type"] == creach.GRASP_TYPE[side]
    h = rec["height"][sel].astype(np.float64)
    d = rec["direction"][sel].astype(np.float64)
    heights = np.sort(_kmeans(h[:, None], k, seed)[:, 0])
    dirs = _kmeans(d, k, seed)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    elev = np.degrees(np.arcsin(np.clip(dirs[:, 1], -1, 1)))  # canonical y is up
    hh, ee = np.meshgrid(heights, elev, indexing="ij")
    hh, ee = hh.ravel(), ee.ravel()
    rec_elev = np.degrees(np.arcsin(np.clip(d[:, 1], -1, 1)))
    supported = np.array([bool(np.any((np.abs(h - a) < SUPPORT_HEIGHT_M) & (np.abs(rec_elev - b) <
                                                                              SUPPORT_ELEVATION_DEG)))
                          for a, b in zip(hh, ee, strict=True)])
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, len(hh))
    e = np.radians(ee)
    approach = np.stack([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)], 1)
    targets = np.stack([rng.uniform(-2, 2, len(hh)), rng.uniform(-2, 2, len(hh)), hh], 1)
    return EvalRequests(targets, approach, hh, ee, supported)


def _summary(res: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, float]:
    return {"pairs": int(mask.sum()),
            "direction_deg": float(res["direction"][mask].mean()),
            "direction_deg_median": float(np.median(res["direction"][mask])),
            "wrist_cm": float(res["wrist"][mask].mean() * 100),
            "wrist_cm_median": float(np.median(res["wrist"][mask]) * 100),
            "lowest_z_cm": float(np.abs(res["lowest"][mask]).mean() * 100),
            **plausibility_summary(res, mask)}


def plausibility_columns(plaus: list[dict]) -> dict[str, np.ndarray]:
    """Per-body plausibility figures (:func:`~service.core.plausibility.plausibility`) as columns."""
    margin = [np.nan if p["balance_margin_cm"] is None else p["balance_margin_cm"] for p in plaus]
    return {"balanced": np.array([p["balanced"] for p in plaus], bool), "margin_cm": np.array(margin, float),
            "both_legs": np.array([p["left_leg_supported"] and p["right_leg_supported"] for p in plaus], bool),
            "lean_deg": np.array([p["trunk_lean_deg"] for p in plaus], float)}


def plausibility_summary(res: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, float]:
    """Share balanced, mean balance margin (over bodies with a base of support), share with both legs supported,
    mean trunk lean."""
    margin = res["margin_cm"][mask]
    return {"balanced_share": float(res["balanced"][mask].mean()),
            "balance_margin_cm": float(np.nanmean(margin)) if np.isfinite(margin).any() else float("nan"),
            "both_legs_share": float(res["both_legs"][mask].mean()),
            "trunk_lean_deg": float(res["lean_deg"][mask].mean())}


def run_side(bundle: ModelBundle, req: EvalRequests, side: str, correct: bool, seed: int, chunk: int = 400,
             progress: Callable[[int], object] | None = None) -> tuple[dict, float, float]:
    """All pairs of one arm and mode: per-pair errors and the mean inference time per body (ms): wall clock and
    process CPU time (what it costs on a free core; wall time stretches on a shared machine)."""
    out = {"direction": [], "wrist": [], "lowest": [], "balanced": [], "margin_cm": [], "both_legs": [],
           "lean_deg": []}
    elapsed = cpu = 0.0
    for i in range(0, len(req.targets), chunk):
        sl = slice(i, i + chunk)
        t, c = time.perf_counter(), time.process_time()
        r = reaching_bodies(bundle, req.targets[sl], req.approach[sl], side, seed=seed + i, correct=correct)
        elapsed += time.perf_counter() - t
        cpu += time.process_time() - c
        out["direction"].append(r.direction_error_deg)
        out["wrist"].append(r.wrist_error_m)
        out["lowest"].append(r.lowest_z_m)
        for key, col in plausibility_columns(r.plausibility).items():
            out[key].append(col)
        if progress:
            progress(len(r.wrist_error_m))
    n = len(req.targets)
    return {k: np.concatenate(v) for k, v in out.items()}, elapsed / n * 1000.0, cpu / n * 1000.0


def diversity_cm(bundle: ModelBundle, req: EvalRequests, side: str, correct: bool, n_pairs: int = 24, samples: int = 8,
                 seed: int = 0) -> float:
    """Mean over supported pairs of the pose diversity of ``samples`` bodies, aligned at the reaching wrist."""
    rng = np.random.default_rng(seed)
    ids = rng.choice(np.nonzero(req.supported)[0], size=min(n_pairs, int(req.supported.sum())), replace=False)
    r = reaching_bodies(bundle, req.targets[ids], req.approach[ids], side, num_samples=samples, seed=seed,
                        correct=correct)
    body = bundle.bodies.get(r.body_model)
    with torch.no_grad():
        posed = body(**{k: torch.as_tensor(v, dtype=body.dtype) for k, v in r.params.items()})
    verts = posed.vertices.double().numpy().reshape(len(ids), samples, -1, 3)
    wrists = posed.joints[:, WRIST[side]].double().numpy().reshape(len(ids), samples, 3)
    eye = np.broadcast_to(np.eye(3), (samples, 3, 3))
    return float(np.mean([metrics.pose_diversity_cm(verts[i], wrists[i], eye) for i in range(len(ids))]))


def evaluate(bundle: ModelBundle, data_root: Path, k: int = 60, seed: int = 0, split: str = "test",
             diversity_pairs: int = 24, progress: Callable[[int], object] | None = None) -> dict:
    """The full table: per arm, per mode (corrected / network only), all pairs and the supported subset."""
    rec = load_split(Path(data_root), split)
    reaching_bodies(bundle, [[0.0, 0.0, 1.0]], [[0.0, 1.0, 0.0]], "right")  # warm-up: models and caches built
    results: dict = {"k": k, "pairs_per_arm": k * k, "seed": seed, "split": split, "records": len(rec["height"]),
                     "arms": {}}
    for side in ("right", "left"):
        req = eval_requests(rec, side, k, seed)
        arm = {"supported_pairs": int(req.supported.sum())}
        for mode, correct in (("corrected", True), ("network_only", False)):
            res, ms, cpu_ms = run_side(bundle, req, side, correct, seed, progress=progress)
            bands = {}
            for lo, hi, name in HEIGHT_BANDS:
                m = (req.height >= lo) & (req.height < hi) & req.supported
                if m.any():
                    bands[name] = _summary(res, m)
            arm[mode] = {"all": _summary(res, np.ones(len(req.height), bool)),
                         "supported": _summary(res, req.supported), "supported_by_band": bands,
                         "diversity_cm": diversity_cm(bundle, req, side, correct, n_pairs=diversity_pairs, seed=seed),
                         "ms_per_body": ms, "cpu_ms_per_body": cpu_ms}
        results["arms"][side] = arm
    return results


def format_table(results: dict) -> str:
    """The eval as a Markdown table."""
    lines = ["| arm | mode | pairs | direction ° (median) | wrist cm (median) | lowest z cm | balanced % (margin cm) "
             "| both legs % | trunk lean ° | diversity cm | ms/body (CPU ms) |", "|---" * 11 + "|"]
    for side, arm in results["arms"].items():
        for mode in ("corrected", "network_only"):
            m = arm[mode]
            for subset in ("all", "supported"):
                s = m[subset]
                lines.append(f"| {side} | {mode.replace('_', ' ')} | {subset} {s['pairs']} | "
                             f"{s['direction_deg']:.2f} ({s['direction_deg_median']:.2f}) | {s['wrist_cm']:.2f} "
                             f"({s['wrist_cm_median']:.2f}) | {s['lowest_z_cm']:.2f} | "
                             f"{100 * s['balanced_share']:.0f} ({s['balance_margin_cm']:.1f}) | "
                             f"{100 * s['both_legs_share']:.0f} | {s['trunk_lean_deg']:.1f} | "
                             f"{m['diversity_cm']:.1f} | "
                             f"{m['ms_per_body']:.1f} ({m['cpu_ms_per_body']:.1f}) |")
    lines += ["", "Corrected bodies by wrist height (supported pairs):", "",
              "| arm | band | pairs | balanced % (margin cm) | both legs % | trunk lean ° |", "|---" * 6 + "|"]
    for side, arm in results["arms"].items():
        for name, s in arm["corrected"]["supported_by_band"].items():
            lines.append(f"| {side} | {name} | {s['pairs']} | {100 * s['balanced_share']:.0f} "
                         f"({s['balance_margin_cm']:.1f}) | {100 * s['both_legs_share']:.0f} | "
                         f"{s['trunk_lean_deg']:.1f} |")
    return "\n".join(lines)


def render_preview(bundle: ModelBundle, path: Path, heights: Sequence[float] = (0.15, 0.5, 0.9, 1.3, 1.7),
                   per_row: int = 5, seed: int = 0, size: int = 260) -> Path:
    """A PNG grid: one row per wrist height, corrected right-arm bodies for elevations across the reachable band,
    seen from the body's right and front-right; red cube = target, red dots = the requested arm direction."""
    from service.core.render import PALETTE, MeshItem, encode_png, render_views
    from service.training.synth.reaches import elevation_band

    cube_v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    cube_f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                       [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    floor = MeshItem(np.array([[-0.5, -0.2, -0.002], [0.5, -0.2, -0.002], [0.5, 1.0, -0.002], [-0.5, 1.0, -0.002]]),
                     np.array([[0, 1, 2], [0, 2, 3]]), PALETTE["floor"])
    mast = MeshItem(np.array([[0, 0.4, 2.05], [0.001, 0.4, 2.05], [0, 0.401, 2.05]]), np.array([[0, 1, 2]]),
                    (1.0, 1.0, 1.0))
    rows = []
    for h in heights:
        lo, hi = elevation_band(np.array([h]))
        elev = np.radians(np.linspace(lo[0] + 5, hi[0] - 5, per_row))
        approach = np.stack([np.zeros(per_row), np.cos(elev), np.sin(elev)], 1)  # the body stands at +y
        targets = np.tile([0.0, 0.0, h], (per_row, 1))
        r = reaching_bodies(bundle, targets, approach, "right", seed=seed)
        body = bundle.bodies.get(r.body_model)
        with torch.no_grad():
            verts = body(**{k: torch.as_tensor(v, dtype=body.dtype) for k, v in r.params.items()}).vertices.numpy()
        tiles = []
        for i in range(per_row):
            stick = targets[i] + np.outer(np.linspace(0, 0.35, 8)[1:], approach[i])
            items = [floor, mast, MeshItem(verts[i], body.faces, PALETTE["body"]),
                     MeshItem(cube_v * 0.025 + targets[i], cube_f, PALETTE["marker"])]
            items += [MeshItem(cube_v * 0.008 + p, cube_f, PALETTE["marker"]) for p in stick]
            tiles.append(render_views(items, views=("right", "front_right"), size=size, up="z"))
        row = np.concatenate(tiles, axis=1)
        row[:, :: size * 2] = 120  # tile separators
        rows += [row, np.full((3, row.shape[1], 3), 60, np.uint8)]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_png(np.concatenate(rows[:-1], axis=0)))
    return path


def update_card(card_path: Path, results: dict, command: str, checkpoint_sha256: str) -> bool:
    """Write the eval figures into the model card when it describes the evaluated checkpoint file."""
    import json

    if not card_path.is_file():
        return False
    card = json.loads(card_path.read_text())
    if card.get("sha256") != checkpoint_sha256:
        return False
    arms = results["arms"]
    card.setdefault("figures", {})["eval"] = {
        "command": command, "k": results["k"], "pairs_per_arm": results["pairs_per_arm"],
        **{f"{side}_{mode}_{subset}": {m: round(v, 3) for m, v in arms[side][mode][subset].items()}
           for side in arms for mode in ("corrected", "network_only") for subset in ("all", "supported")},
        **{f"{side}_{mode}_diversity_cm": round(arms[side][mode]["diversity_cm"], 2)
           for side in arms for mode in ("corrected", "network_only")},
        **{f"{side}_{mode}_ms_per_body": round(arms[side][mode]["ms_per_body"], 2)
           for side in arms for mode in ("corrected", "network_only")},
        **{f"{side}_{mode}_cpu_ms_per_body": round(arms[side][mode]["cpu_ms_per_body"], 2)
           for side in arms for mode in ("corrected", "network_only")},
    }
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    return True
