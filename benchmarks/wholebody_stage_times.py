"""Stage timings and iterations of whole-body runs (fast profile, one sample, warm caches) on the bundled demo
scene, in process: where a repeated job's time goes (docs/decisions/wholebody-speed-profile.md).

    GRASP_TORCH_THREADS=1 python benchmarks/wholebody_stage_times.py [--seeds 4]
"""

from __future__ import annotations

import argparse
import time

from service.cli.compute import load_cpu_bundle
from service.core.wholebody.pipeline import synthesize_wholebody
from service.procedural.scenes import sample_scene
from service.settings import Settings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=4)
    args = ap.parse_args()
    bundle = load_cpu_bundle(Settings())  # GRASP_TORCH_THREADS, as the service reads it
    scene = sample_scene()
    synthesize_wholebody(bundle, scene.object, scene.receptacle, "right", seed=0)  # caches and kernels
    for seed in range(args.seeds):
        t0 = time.perf_counter()
        r = synthesize_wholebody(bundle, scene.object, scene.receptacle, "right", seed=seed)
        stages = ", ".join(f"{k.removesuffix('_ms')} {v:.0f}" for k, v in r.timings.items())
        print(f"seed {seed}: {time.perf_counter() - t0:.2f} s; iterations {r.iterations}; ms: {stages}", flush=True)


if __name__ == "__main__":
    main()
