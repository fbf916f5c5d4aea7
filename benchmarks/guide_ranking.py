"""Which guiding hand should a whole-body sample follow? On the spots of ``eval wholebody``, a body is optimised
(fast profile) from *every* CGrasp candidate of each sample, as ``eval contact-ceiling`` does; then each ranking rule
picks one candidate per sample from the guides' own figures, and the table gives the final bodies' contact and
penetrations under each rule, beside the service's ranking and the oracle (the best final contact with both
penetrations within 0.7 %, picked in hindsight) (docs/decisions/grasp-contact-ceilings.md).

    GRASP_TORCH_THREADS=1 python benchmarks/guide_ranking.py [--configs 12] [--samples 2] [--json-out PATH]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

import numpy as np
from scipy.stats import spearmanr

import service.training.eval.contact_ceiling as ceiling
from service.core.bundle import ModelBundle
from service.core.grasp.object import prepare_object
from service.training.eval.wholebody import spots, warm_caches

LIMIT_PCT = 0.7


def with_band_contact(original: Callable) -> Callable:
    """``candidate_grasps`` that also gives each candidate its in-band contact: the share of hand vertices in the
    metrics' band (−1, +1] mm, which excludes the penetrating vertices that the contact stage pushes out."""

    def candidates(bundle, object_mesh, *args, **kwargs):
        grasps = original(bundle, object_mesh, *args, **kwargs)
        gobj, _ = prepare_object(bundle, object_mesh)
        v = np.asarray(grasps.vertices)
        sd = 1000.0 * gobj.signed_distance(v.reshape(-1, 3), max_distance=0.02).reshape(v.shape[:2])
        for m, d in zip(grasps.metrics, sd, strict=True):
            m["band_contact"] = float(((d > -1.0) & (d <= 1.0)).mean())
        return grasps

    return candidates


RULES: dict[str, Callable[[dict], float]] = {
    "most guide contact": lambda g: g["contact_ratio"],
    "most in-band contact": lambda g: g["band_contact"],
    "guide contact − 0.01·pen%": lambda g: g["contact_ratio"] - 0.01 * g["penetration_pct"],
    "whole-percent pen., then contact": lambda g: -10.0 * np.floor(g["penetration_pct"]) + g["contact_ratio"],
    "least penetration": lambda g: -g["penetration_pct"],
}


def pick(rows: list[dict], rule: str | Callable[[dict], float]) -> dict[str, float]:
    """Mean final figures of the candidates a rule picks (among those touching and with the fewest receptacle
    vertices, as the service's ranking starts)."""
    out = {"contact": [], "hand_pen": [], "body_pen": []}
    for r in rows:
        g, f = r["guides"], r["final"]
        if rule == "service":
            j = next(i for i, x in enumerate(g) if x["chosen"])
        elif rule == "oracle":
            j = int(np.argmax([x["hand_object_contact_ratio"] if max(x["hand_object_penetration_pct"],
                               x["body_receptacle_penetration_pct"]) <= LIMIT_PCT else -1.0 for x in f]))
        else:
            inside = np.array([x["receptacle_vertices_inside"] for x in g])
            touch = np.array([x["contact_ratio"] > 0 for x in g])
            ok = touch & (inside == inside[touch].min()) if touch.any() else np.ones(len(g), bool)
            score = np.where(ok, [rule(x) for x in g], -np.inf)
            j = int(np.argmax(score))
        out["contact"].append(f[j]["hand_object_contact_ratio"])
        out["hand_pen"].append(f[j]["hand_object_penetration_pct"])
        out["body_pen"].append(f[j]["body_receptacle_penetration_pct"])
    return {k: float(np.mean(v)) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", type=int, default=12)
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json-out")
    args = ap.parse_args()
    ceiling.candidate_grasps = with_band_contact(ceiling.candidate_grasps)
    bundle = ModelBundle.load(torch_threads=1)
    rows = []
    for i, spot in enumerate(spots(args.configs, args.seed)):
        warm_caches(bundle, spot)
        res = ceiling.every_candidate_wholebody(bundle, spot.object, spot.receptacle, spot.hand,
                                                num_samples=args.samples, seed=args.seed + i)
        k = res.samples[0].guide["candidates"]
        for s in range(args.samples):
            group = res.samples[s * k:(s + 1) * k]
            rows.append({"spot": spot.name, "guides": [g.guide for g in group], "final": [g.metrics for g in group]})
        print(f"{i + 1}/{args.configs} {spot.name}", flush=True)
    table = {name: pick(rows, rule) for name, rule in {"service": "service", **RULES, "oracle": "oracle"}.items()}
    for name, t in table.items():
        print(f"{name:>34}: contact {t['contact']:.3f}  hand–object pen. {t['hand_pen']:.2f} %  "
              f"body–receptacle pen. {t['body_pen']:.2f} %")
    rho = {key: float(np.nanmean([spearmanr([x[key] for x in r["guides"]],
                                            [x["hand_object_contact_ratio"] for x in r["final"]])[0] for r in rows]))
           for key in ("contact_ratio", "band_contact", "penetration_pct")}
    print("Spearman of the guide's figure with the final contact, per sample:",
          ", ".join(f"{k} {v:.2f}" for k, v in rho.items()))
    if args.json_out:
        with open(args.json_out, "w") as fh:
            json.dump({"settings": vars(args), "samples": len(rows), "rules": table, "spearman": rho}, fh, indent=1)


if __name__ == "__main__":
    main()
