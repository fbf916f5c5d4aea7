"""How much contact picking among several grasps could buy on the real-object set: the default request (CGrasp +
RefineNet + polish) draws K grasps per object, hand and direction (the protocol of ``eval cgrasp --set real``), and
the best of each K is picked *in hindsight* by the exact metrics (an oracle no request can use), under a few
penalties on penetration (docs/decisions/grasp-contact-ceilings.md).

    GRASP_TORCH_THREADS=1 python benchmarks/real_best_of_k.py [--k 4] [--json-out PATH]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from service.cli.compute import load_cpu_bundle
from service.core.grasp.object import prepare_object
from service.core.grasp.pipeline import generate_grasps, grasp_metrics
from service.settings import Settings
from service.training.eval.cgrasp import palm_direction_centres
from service.training.eval.real_objects import load_real_objects


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--directions", type=int, default=24)
    ap.add_argument("--json-out")
    args = ap.parse_args()
    bundle = load_cpu_bundle(Settings())
    approach = -palm_direction_centres("datasets/grasps", args.directions, 0)
    figures: dict[str, list[np.ndarray]] = {"contact": [], "penetration_pct": [], "max_depth_mm": []}
    for i, obj in enumerate(load_real_objects()):
        prepared, _ = prepare_object(bundle, obj.mesh)
        for h, hand in enumerate(("right", "left")):
            a = np.repeat(approach, args.k, 0)  # K latents per direction: consecutive rows
            gs = generate_grasps(bundle, obj.mesh, a, hand, seed=100_000 * i + 1000 * h, with_metrics=False)
            met = grasp_metrics(prepared, gs.vertices, a)
            figures["contact"].append(np.array([m["contact_ratio"] for m in met]).reshape(-1, args.k))
            figures["penetration_pct"].append(np.array([m["penetration_pct"] for m in met]).reshape(-1, args.k))
            figures["max_depth_mm"].append(np.array([m["max_depth_mm"] for m in met]).reshape(-1, args.k))
    c, p, d = (np.concatenate(figures[k]) for k in ("contact", "penetration_pct", "max_depth_mm"))
    rows = np.arange(len(c))
    out = {"k": args.k, "grasps": int(c.size), "first": {"contact": c[:, 0].mean(), "penetration_pct": p[:, 0].mean(),
                                                          "max_depth_mm": d[:, 0].mean()}}
    picks = {"most contact": c, "contact − 0.01·pen%": c - 0.01 * p, "contact − 0.02·pen%": c - 0.02 * p,
             "contact − 0.02·(depth − 2 mm)⁺": c - 0.02 * np.maximum(d - 2.0, 0.0)}
    print(f"K = {args.k}, {c.size} grasps; first of each K: contact {c[:, 0].mean():.3f}, penetration "
          f"{p[:, 0].mean():.2f} %, max depth {d[:, 0].mean():.2f} mm")
    for name, score in picks.items():
        j = score.argmax(1)
        out[name] = {"contact": c[rows, j].mean(), "penetration_pct": p[rows, j].mean(),
                     "max_depth_mm": d[rows, j].mean()}
        print(f"  best of {args.k} by {name}: contact {c[rows, j].mean():.3f}, penetration {p[rows, j].mean():.2f} %, "
              f"max depth {d[rows, j].mean():.2f} mm")
    if args.json_out:
        with open(args.json_out, "w") as fh:
            json.dump(out, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
