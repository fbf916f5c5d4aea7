"""First and repeated whole-body jobs on never-seen receptacles, in process, two checkouts side by side: each round
runs the old tree, then the new one, each in a fresh process with an empty disk cache (warm-up first, as a worker),
then a first job per scene and one repeat; the medians over the rounds and their ratio. In process there is no
service around the job, so the stage times are the pipeline's own (``bench cold`` measures the service).

    GRASP_TORCH_THREADS=1 python benchmarks/first_job_side_by_side.py OLD_TREE NEW_TREE [--rounds 3]
        [--scene pod_10k --scene pod_50k] [--json-out OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

ONE_TREE = """
import json, sys, time
from service.benchmarks.cold import cold_scenes
from service.runtime import bundle_loader
from service.core.wholebody.pipeline import synthesize_wholebody
bundle = bundle_loader("cpu", None, 32, 1, sys.argv[1], 2048, wholebody=True)()  # warmed as a worker is
scenes = {s.name: s for s in cold_scenes()}
out = {}
for name in sys.argv[2:]:
    s = scenes[name]
    for job, seed in (("first", 0), ("again", 1)):
        t = time.perf_counter()
        r = synthesize_wholebody(bundle, s.object, s.receptacle, "right", seed=seed)
        out[f"{name} {job}"] = {"total": 1000 * (time.perf_counter() - t),
                                **{k: r.timings[f"{k}_ms"] for k in ("reaching_field", "grasp", "reach",
                                                                     "optimisation", "metrics")}}
print(json.dumps(out))
"""


def one_run(tree: str, scenes: list[str]) -> dict:
    """The figures of one fresh process of ``tree`` (ms per job and stage)."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "PYTHONPATH": tree, "GRASP_TORCH_THREADS": "1"}
        res = subprocess.run([sys.executable, "-c", ONE_TREE, cache, *scenes], env=env, cwd=tree,
                             capture_output=True, text=True, check=True)  # (-c puts the working folder first)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scene", action="append", default=None)
    ap.add_argument("--json-out")
    args = ap.parse_args()
    scenes = args.scene or ["pod_10k", "pod_50k"]
    runs: dict[str, list[dict]] = {"old": [], "new": []}
    for r in range(args.rounds):
        for side in ("old", "new"):
            runs[side].append(one_run(getattr(args, side), scenes))
            print(f"round {r + 1} {side}: " + ", ".join(f"{k} {v['total']:.0f} ms" for k, v in runs[side][-1].items()),
                  flush=True)
    print("| job | stage | old ms | new ms | new/old |\n|---|---|---|---|---|")
    table = {}
    for job, stages in runs["old"][0].items():
        for stage in stages:
            old = statistics.median(run[job][stage] for run in runs["old"])
            new = statistics.median(run[job][stage] for run in runs["new"])
            table[f"{job} {stage}"] = {"old": old, "new": new}
            print(f"| {job} | {stage} | {old:.0f} | {new:.0f} | {new / old:.2f} |")
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump({"old": args.old, "new": args.new, "runs": runs, "medians": table}, f, indent=1)


if __name__ == "__main__":
    main()
