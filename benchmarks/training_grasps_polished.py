"""The training grasps themselves, through the service's polish: the contact a CGrasp that reproduced its training set
exactly would reach after the default polish (docs/decisions/grasp-contact-ceilings.md).

Each grasp of the chosen shards of ``datasets/grasps_v2`` is turned into its object's own frame (the synthesiser
posed each object by a random yaw), polished there with the default :class:`PolishConfig` towards its own palm
direction, and measured before and after with the metrics' exact signed distance (DESIGN §7).

    GRASP_TORCH_THREADS=1 python benchmarks/training_grasps_polished.py --shard 20 --shard 40 \\
        --json-out benchmarks/training_grasps_polished.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from service.core import metrics as metrics_mod
from service.core.bundle import ModelBundle
from service.core.grasp.hand import HandSpec, hand_spec
from service.core.grasp.object import GraspObject, bundle_basis
from service.core.grasp.polish import polish_grasps
from service.core.paths import REPO_ROOT
from service.runtime import bundle_loader
from service.training.synth.grasps.frames import in_object_frame
from service.training.synth.grasps.shards import shard_objects

DATASET = REPO_ROOT / "datasets" / "grasps_v2"


def figures(obj: GraspObject, vertices: np.ndarray) -> tuple[float, float, float]:
    """Contact ratio, penetration % and max depth (mm) of one hand's vertices [V, 3]."""
    sd = obj.signed_distance(vertices, max_distance=0.02)
    return (metrics_mod.contact_ratio(sd), metrics_mod.penetration_percentage(sd),
            metrics_mod.max_penetration_depth_mm(sd))


def shard_rows(bundle: ModelBundle, spec: HandSpec, shard: int) -> list[dict]:
    """Per grasp of shard ``shard``: its family, the stored contact ratio, and the figures before and after."""
    j0 = spec.j0["right"]
    rows = []
    for entry, mesh, sel, grasps in shard_objects(DATASET, shard):
        obj = GraspObject(mesh, bundle_basis(bundle))
        go, tr, target = in_object_frame(grasps, sel, j0)
        go, hp, tr, target = (torch.as_tensor(a, dtype=torch.float32)
                              for a in (go, grasps["hand_pose"][sel], tr - obj.origin, target))
        with torch.no_grad():
            before = spec.skinned(go, hp, tr).double().numpy() + obj.origin
            after = spec.skinned(*polish_grasps(spec, obj, "right", go, hp, tr, target)).double().numpy() + obj.origin
        for i, g in enumerate(sel):
            rows.append({"shard": shard, "family": entry["family"], "stored_contact": float(grasps["contact_ratio"][g]),
                         "before": figures(obj, before[i]), "after": figures(obj, after[i])})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shard", type=int, action="append", default=None)
    ap.add_argument("--json-out")
    args = ap.parse_args()
    bundle = bundle_loader("cpu", None, 32, 1)()
    spec = hand_spec(bundle, "standin")
    rows = [r for shard in (args.shard or [20]) for r in shard_rows(bundle, spec, shard)]
    summary = {}
    for tag in ("before", "after"):
        x = np.array([r[tag] for r in rows])
        summary[tag] = {"contact_mean": float(x[:, 0].mean()), "contact_median": float(np.median(x[:, 0])),
                        "penetration_pct_mean": float(x[:, 1].mean()), "max_depth_mm_mean": float(x[:, 2].mean()),
                        "touching_pct": float(100 * (x[:, 0] > 0).mean())}
        s = summary[tag]
        print(f"{tag:6s} ({len(rows)} grasps): contact {s['contact_mean']:.3f} (median {s['contact_median']:.3f}), "
              f"penetration {s['penetration_pct_mean']:.2f} %, max depth {s['max_depth_mm_mean']:.2f} mm, "
              f"touching {s['touching_pct']:.1f} %")
    print("| family | grasps | contact before → after | penetration % before → after |\n|---|---|---|---|")
    for fam in sorted({r["family"] for r in rows}):
        x = [r for r in rows if r["family"] == fam]
        b, a = np.array([r["before"] for r in x]), np.array([r["after"] for r in x])
        print(f"| {fam} | {len(x)} | {b[:, 0].mean():.3f} → {a[:, 0].mean():.3f} | {b[:, 1].mean():.2f} → "
              f"{a[:, 1].mean():.2f} |")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps({"shards": args.shard or [20], "summary": summary, "rows": rows},
                                                  indent=1))


if __name__ == "__main__":
    main()
