"""Grasp-synthesiser throughput on a fixed object set, for comparing two checkouts on one machine
(docs/decisions/grasp-synth-speed.md).

    PYTHONPATH=<checkout> GRASP_TORCH_THREADS=1 python benchmarks/grasp_synth_speed.py [--objects 13]
        [--per-object 10] [--set key=value ...] [--json-out PATH]

The first ``--objects`` training objects (round-robin over the families, one each for 13), ``--per-object``
accepted grasps wanted each, one torch thread, after a warm-up object; prints accepted grasps, candidates,
acceptance, grasps a minute, the accepted hands' median contact ratio and the rejection counts. ``--set`` overrides
a ``GraspSynthConfig`` field.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=13)
    ap.add_argument("--per-object", type=int, default=10)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json-out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from service.procedural.objects import generate
    from service.training.synth.grasps.config import GraspSynthConfig
    from service.training.synth.grasps.dataset import _object_seed, select_objects
    from service.training.synth.grasps.synthesizer import GraspSynthesizer

    over = {k: float(v) if "." in v else int(v) for k, v in (s.split("=", 1) for s in args.set)}
    synth = GraspSynthesizer(config=GraspSynthConfig(**over))
    specs = select_objects(args.objects, "train", 0)
    objects = [generate(s) for s in specs]
    synth.synthesize(objects[0].mesh, 1, 0)  # warm-up: imports, first calls
    t0 = time.perf_counter()
    accepted, candidates, rejected, contact = 0, 0, {}, []
    for spec, obj in zip(specs, objects, strict=True):
        res = synth.synthesize(obj.mesh, args.per_object, _object_seed(0, spec.object_id))
        accepted += len(res.grasps)
        candidates += res.candidates
        contact += [g.contact_ratio for g in res.grasps]
        for key, val in res.rejected.items():
            rejected[key] = rejected.get(key, 0) + val
    seconds = time.perf_counter() - t0
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    row = {"commit": commit, "objects": len(specs), "per_object": args.per_object, "overrides": over,
           "accepted": accepted, "candidates": candidates, "acceptance": round(accepted / max(candidates, 1), 4),
           "seconds": round(seconds, 1), "grasps_per_minute": round(60 * accepted / seconds, 1),
           "median_contact_ratio": round(float(np.median(contact)), 4) if contact else None, "rejected": rejected}
    print(json.dumps(row))
    if args.json_out:
        args.json_out.write_text(json.dumps(row, indent=1) + "\n")


if __name__ == "__main__":
    main()
