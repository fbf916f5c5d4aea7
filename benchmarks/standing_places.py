"""Which reaching directions leave a body a standing place it can use: CReach bodies (with the correction and the
stance step, as the whole-body pipeline starts from them) for every direction of the whole-body eval's fields, for a
1.5 m, the default 1.7 m and a 1.9 m body, measured against the receptacle; and how the directions' weights — the
paper's, the paper's times an analytic arm-length model, the paper's times the data-driven reach share of
``service/core/standing`` — put the probability on the usable ones (docs/decisions/standing-places-reachability.md).

    GRASP_TORCH_THREADS=1 python benchmarks/standing_places.py [--configs 12] [--judge-all] [--json-out PATH]
    GRASP_TORCH_THREADS=1 python benchmarks/standing_places.py --wholebody [--samples 2] [--seed 0] [--json-out PATH]

A body is *usable* when it is balanced (DESIGN §7) and at most ``PENETRATION_PCT`` of its vertices lie 1 mm or more
inside the receptacle; its trunk lean and head clearance are reported too. For each weighting the table gives the
probability-weighted share of usable bodies, their mean penetration and lean, and how well the weight separates
usable from unusable directions (ROC AUC over directions).

``--wholebody`` runs the whole-body pipeline (fast profile) on the same spots for the three bodies instead, with the
standing-place stage and without it (the paper's field), from the same seeds, and prints the eval's figures."""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from service.core.bundle import ModelBundle
from service.core.plausibility import plausibility, regions_of
from service.core.reach.pipeline import reaching_bodies
from service.core.reaching_field import compute_reaching_field
from service.core.standing.body_reach import KEPT, BodyReachConfig, direction_reach, envelope_of, wrist_distances
from service.core.standing.body_size import BodySize, requested_size
from service.core.standing.envelope import SLAB, SLABS
from service.core.standing.occupancy import occupancy
from service.core.wholebody.scene_data import scene_data
from service.training.eval.wholebody import spots

PENETRATION_PCT = 0.7  # DESIGN §8's whole-body bound, here on the bodies the optimisation starts from
SIZES = {"1.5 m": -2.0, "1.7 m": 0.0, "1.9 m": 2.0}  # the neutral stand-in's first shape coefficient
LEAN_ALLOWANCE = 0.15  # /H: how far a leaning body's shoulder gets ahead of its front (the analytic model)


def analytic_score(field, scene, object_vertices: np.ndarray, size: BodySize, cfg: BodyReachConfig) -> np.ndarray:
    """The analytic model's margin (m, ≥ 0: reachable): the arm's horizontal reach (upper arm level, forearm along
    the direction) plus a lean allowance, less how far beyond the wrist the receptacle reaches below the wrist."""
    d = field.directions
    t = wrist_distances(object_vertices, d, cfg.palm_to_wrist_m)
    wrist_z = field.centre[2] + t * d[:, 2]
    out_along = t * np.sqrt(1.0 - d[:, 2] ** 2)
    uniq, inverse = np.unique(np.round(field.horizontal_directions, 9), axis=0, return_inverse=True)
    occ = occupancy(scene, field.centre, uniq / np.linalg.norm(uniq, axis=1, keepdims=True), size.height_m, field.hand)
    per_sample = np.diff(occ.counts, axis=-1) > 0  # [A, S, 3, R]
    r = occ.start_m + occ.step_m * np.arange(occ.samples)
    slab_top = (np.arange(SLABS) + 1) * SLAB * size.height_m
    need = np.zeros(len(d))
    for i, (a, wz) in enumerate(zip(inverse.reshape(-1), wrist_z, strict=True)):
        below = per_sample[a, slab_top - SLAB * size.height_m < wz].any(axis=(0, 1))
        ahead = r[below & (r >= 0)]
        need[i] = (ahead.max() + cfg.clearance_m if len(ahead) else 0.0) - out_along[i]
    reach = size.upper_arm_m + size.forearm_m * np.sqrt(1.0 - d[:, 2] ** 2) + LEAN_ALLOWANCE * size.height_m
    return reach - need


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """ROC AUC of ``score`` for the boolean ``label`` (ties count half); NaN with one class only."""
    pos, neg = score[label], score[~label]
    if not len(pos) or not len(neg):
        return float("nan")
    greater = (pos[:, None] > neg[None]).mean()
    ties = (pos[:, None] == neg[None]).mean()
    return float(greater + 0.5 * ties)


def measure_spot(bundle: ModelBundle, spot, size: BodySize, betas: np.ndarray, cfg: BodyReachConfig) -> dict:
    """Every direction of the spot's field: its CReach body's figures and the three weightings."""
    sd = scene_data(bundle, spot.object, spot.receptacle, ())
    obj_v = np.asarray(spot.object.vertices, dtype=np.float64)
    field = compute_reaching_field(obj_v, sd.scene, spot.hand)
    reach = direction_reach(field, sd.scene, obj_v, size, envelope_of(bundle), cfg)
    analytic = analytic_score(field, sd.scene, obj_v, size, cfg)
    wrist = field.centre + wrist_distances(obj_v, field.directions, cfg.palm_to_wrist_m)[:, None] * field.directions
    res = reaching_bodies(bundle, wrist, field.directions, spot.hand, betas=betas, num_samples=1, seed=0)
    body = bundle.bodies.get(res.body_model)
    regions = regions_of(body)
    pen, lean, balanced, head = [], [], [], []
    for s in range(0, len(wrist), 64):
        params = {k: torch.as_tensor(v[s:s + 64], dtype=torch.float32) for k, v in res.params.items()}
        with torch.no_grad():
            posed = body(**params)
        verts, joints = posed.vertices.double().numpy(), posed.joints[:, :55].double().numpy()
        for v, j in zip(verts, joints, strict=True):
            sdist = sd.field.signed_distance(v) if sd.field is not None else np.ones(len(v))
            p = plausibility(v, body.faces, j, regions, sd.receptacle_hull)
            pen.append(100.0 * float((sdist <= -0.001).mean()))
            lean.append(p["trunk_lean_deg"])
            balanced.append(bool(p["balanced"]))
            head.append(float(p.get("head_in_receptacle_share") or 0.0))
    pen, lean, balanced, head = map(np.asarray, (pen, lean, balanced, head))
    usable = balanced & (pen <= PENETRATION_PCT)
    paper = field.probabilities
    analytic_ok = (analytic >= 0) & (reach.reason != 0) & (reach.reason != 1)  # the same height limits
    weights = {"paper": paper,
               "paper x analytic": paper * analytic_ok,
               "paper x reach share": paper * reach.share * (reach.reason == KEPT)}
    out = {"spot": spot.name, "directions": len(paper), "usable_share": float(usable.mean()),
           "auc_reach_share": auc(np.where(reach.reason == KEPT, reach.share, -1.0), usable),
           "auc_analytic": auc(np.where(analytic_ok, analytic, analytic - 10.0), usable),
           "per_direction": {"paper": paper.tolist(), "share": reach.share.tolist(), "reason": reach.reason.tolist(),
                             "analytic_m": analytic.tolist(), "usable": usable.tolist(),
                             "penetration_pct": pen.tolist(),
                             "lean_deg": lean.tolist(), "balanced": balanced.tolist(),
                             "elevation_deg": np.degrees(np.arcsin(field.directions[:, 2])).tolist()}}
    for name, w in weights.items():
        if w.sum() <= 0:
            out[name] = None
            continue
        w = w / w.sum()
        out[name] = {"usable": float(w @ usable), "penetration_pct": float(w @ pen), "lean_deg": float(w @ lean),
                     "balanced": float(w @ balanced), "head_inside": float(w @ (head > 0.05))}
    return out


def summary(rows: list[dict]) -> dict:
    """Means over spots (a weighting that keeps nothing at a spot counts the paper's figures there)."""
    out = {"usable_share": float(np.mean([r["usable_share"] for r in rows])),
           "auc_reach_share": float(np.nanmean([r["auc_reach_share"] for r in rows])),
           "auc_analytic": float(np.nanmean([r["auc_analytic"] for r in rows]))}
    for name in ("paper", "paper x analytic", "paper x reach share"):
        figs = [r[name] or r["paper"] for r in rows]
        out[name] = {k: float(np.mean([f[k] for f in figs])) for k in figs[0]}
        out[name]["spots_with_nothing_kept"] = sum(r[name] is None for r in rows)
    return out


WHOLEBODY_KEYS = ("body_receptacle_penetration_pct", "hand_object_penetration_pct", "hand_object_contact_ratio",
                  "hand_match_error_mm", "balance_margin_cm", "trunk_lean_deg")


def wholebody_records(bundle: ModelBundle, configs: int, samples: int, seed: int) -> list[dict]:
    """The fast whole-body pipeline on the eval's spots for each body, with and without the standing-place stage."""
    from service.core.wholebody.guides import CANDIDATES_PER_SAMPLE
    from service.core.wholebody.pipeline import WholeBodyRun
    from service.core.wholebody.profiles import get_profile

    records = []
    for label, first in SIZES.items():
        betas = np.zeros(10)
        betas[0] = first
        for i, spot in enumerate(spots(configs, seed)):
            for body_reach in (False, True):
                run = WholeBodyRun(bundle, spot.object, spot.hand)
                dirs, hor, stats = run.reaching_field(spot.receptacle, (), samples, seed + i, betas=betas,
                                                      body_reach=body_reach)
                guides = run.ranked_guides(dirs, hor, seed + i, CANDIDATES_PER_SAMPLE, True)
                bodies = run.reach_and_optimise(guides, "neutral", betas, get_profile("fast"), seed + i)
                res = run.result(bodies, "fast", seed + i, stats)
                for s in res.samples:
                    records.append({"body": label, "body_reach": body_reach, "spot": spot.name,
                                    "object_height_m": float(spot.object.bounds[:, 2].mean()),
                                    "fallback": bool(stats.get("body_reach_fallback", False)),
                                    "time_s": res.timings["total_ms"] / 1000.0 / len(res.samples),
                                    **{k: s.metrics[k] for k in (*WHOLEBODY_KEYS, "balanced", "left_leg_supported",
                                                                 "right_leg_supported", "head_in_receptacle_share")}})
    return records


def wholebody_table(records: list[dict]) -> str:
    """Means per body and variant (margin over bodies with a base of support)."""
    lines = ["| body | standing places | samples | body–rec. pen. % | hand–obj. pen. % | contact | hand match mm | "
             "balanced % | margin cm | both legs % | lean ° | lean ° 0.6–1.2 m | head inside % | fallback spots |",
             "|" + "---|" * 14]
    for label in SIZES:
        for body_reach in (False, True):
            rs = [r for r in records if r["body"] == label and r["body_reach"] == body_reach]

            def mean(key: str, rs=rs) -> float:
                vals = [float(r[key]) for r in rs if r[key] is not None]
                return float(np.mean(vals)) if vals else float("nan")

            mid = [r["trunk_lean_deg"] for r in rs if 0.6 <= r["object_height_m"] < 1.2]
            lines.append(
                f"| {label} | {'body reach' if body_reach else 'paper'} | {len(rs)} | "
                f"{mean('body_receptacle_penetration_pct'):.2f} | {mean('hand_object_penetration_pct'):.2f} | "
                f"{mean('hand_object_contact_ratio'):.3f} | {mean('hand_match_error_mm'):.2f} | "
                f"{100 * mean('balanced'):.0f} | {mean('balance_margin_cm'):.1f} | "
                f"{100 * np.mean([r['left_leg_supported'] and r['right_leg_supported'] for r in rs]):.0f} | "
                f"{mean('trunk_lean_deg'):.1f} | {np.mean(mid):.1f} | "
                f"{100 * np.mean([(r['head_in_receptacle_share'] or 0) > 0.05 for r in rs]):.0f} | "
                f"{len({r['spot'] for r in rs if r['fallback']})} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", type=int, default=12)
    ap.add_argument("--json-out", type=Path)
    ap.add_argument("--wholebody", action="store_true", help="Whole-body runs with and without the stage.")
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--per-direction", action="store_true", help="Keep every direction's figures in the JSON.")
    ap.add_argument("--judge-all", action="store_true",
                    help="Judge every direction, also where the reach envelope holds no body near it.")
    args = ap.parse_args()
    torch.set_num_threads(1)
    bundle = ModelBundle.load(torch_threads=1)
    if args.wholebody:
        t0 = time.perf_counter()
        records = wholebody_records(bundle, args.configs, args.samples, args.seed)
        print(wholebody_table(records))
        if args.json_out:
            args.json_out.write_text(json.dumps({"records": records, "settings": {
                "configs": args.configs, "samples": args.samples, "seed": args.seed,
                "wall_s": time.perf_counter() - t0}}, indent=1) + "\n")
        return
    cfg = BodyReachConfig(coverage=math.inf) if args.judge_all else BodyReachConfig()
    doc: dict = {"sizes": {}, "settings": {"configs": args.configs, "penetration_pct": PENETRATION_PCT}}
    t0 = time.perf_counter()
    for label, first in SIZES.items():
        betas = np.zeros(10)
        betas[0] = first
        size = requested_size(bundle, betas=betas)
        rows = [measure_spot(bundle, s, size, betas, cfg) for s in spots(args.configs)]
        doc["sizes"][label] = {"height_m": size.height_m, "spots": rows, "summary": summary(rows)}
        sm = doc["sizes"][label]["summary"]
        print(f"\n{label} body ({size.height_m:.2f} m): usable share of all directions {sm['usable_share']:.2f}, "
              f"AUC reach share {sm['auc_reach_share']:.2f}, analytic {sm['auc_analytic']:.2f}")
        print("| weighting | usable | balanced | penetration % | lean ° | head inside | spots with nothing kept |")
        print("|---|---|---|---|---|---|---|")
        for name in ("paper", "paper x analytic", "paper x reach share"):
            f = sm[name]
            print(f"| {name} | {f['usable']:.2f} | {f['balanced']:.2f} | {f['penetration_pct']:.2f} | "
                  f"{f['lean_deg']:.1f} | {f['head_inside']:.2f} | {f['spots_with_nothing_kept']} |")
        for r in rows:
            def cell(name: str, r=r) -> str:
                return "-" if r[name] is None else f"{r[name]['usable']:.2f}"
            print(f"  {r['spot']:24s} dirs {r['directions']:4d} usable {r['usable_share']:.2f} | paper "
                  f"{cell('paper')} analytic {cell('paper x analytic')} share {cell('paper x reach share')} | AUC "
                  f"{r['auc_reach_share']:.2f} / {r['auc_analytic']:.2f}")
    doc["settings"]["wall_s"] = time.perf_counter() - t0
    if not args.per_direction:
        for size in doc["sizes"].values():
            for row in size["spots"]:
                row.pop("per_direction")
    if args.json_out:
        args.json_out.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
