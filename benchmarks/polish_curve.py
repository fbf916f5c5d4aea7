"""The real-object eval with the grasp polish's settings overridden: the contact–penetration trade-off of the polish
on objects it was never tuned on (docs/decisions/grasp-polish-real-objects.md).

    python benchmarks/polish_curve.py NAME:key=value,key=value ... [--procedural] [--json-out PATH]

Each argument is one row: ``key`` a field of ``PolishConfig`` (``steps``, ``w_attract``, ``attract_radius_m``, ...)
or of its snaps, prefixed ``coarse0.``, ``coarse1.`` or ``fine.`` (``fine.rounds=4``, ``coarse0.scales=0.6/0.8/1.0``:
sequences with ``/``). ``default`` alone is the shipped polish. Prints one line per row: contact, penetration %, max
depth, direction error, grasps touching, diversity, wall seconds (real set; ``--procedural`` adds the held-out
families under the same protocol).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

from service.cli.compute import load_cpu_bundle
from service.core.grasp.polish import PolishConfig
from service.settings import Settings
from service.training.eval.cgrasp_real import run_real_eval


def _value(text: str) -> object:
    if "/" in text:
        return tuple(float(x) for x in text.split("/"))
    return int(text) if text.lstrip("-").isdigit() else float(text)


def polish_config(spec: str) -> PolishConfig:
    """A PolishConfig from ``key=value,...`` (``default``: the shipped one)."""
    cfg = PolishConfig()
    if spec == "default":
        return cfg
    top: dict = {}
    coarse = list(cfg.coarse)
    fine = cfg.snap
    for item in spec.split(","):
        key, text = item.split("=")
        value = _value(text)
        if key.startswith("coarse"):
            i, field = int(key[6]), key.split(".", 1)[1]
            coarse[i] = dataclasses.replace(coarse[i], **{field: value})
        elif key.startswith("fine."):
            fine = dataclasses.replace(fine, **{key[5:]: value})
        else:
            top[key] = value
    return dataclasses.replace(cfg, coarse=tuple(coarse), snap=fine, **top)


def main(argv: list[str]) -> None:
    sets = ("real", "procedural") if "--procedural" in argv else ("real",)
    json_out = argv[argv.index("--json-out") + 1] if "--json-out" in argv else None
    rows = [a for a in argv if ":" in a or a == "default"]
    bundle = load_cpu_bundle(Settings())
    out = {}
    for row in rows:
        name, _, spec = row.partition(":") if ":" in row else ("default", "", "default")
        t0 = time.perf_counter()
        rep = run_real_eval(bundle, sets_to_run=sets, polish_config=polish_config(spec or "default"),
                            progress=False)
        for which, s in rep["sets"].items():
            o = s["overall"]
            print(f"{name:>14} {which:>10}: contact {o['contact_ratio']:.3f}  pen {o['penetration_pct']:.2f} %  "
                  f"max depth {o['max_depth_mm']:.2f} mm  dir {o['direction_error']['mean']:.2f}°  "
                  f"touching {100 * o['touching']:.1f} %  diversity {o['diversity_cm']:.2f} cm  "
                  f"({time.perf_counter() - t0:.0f} s)  [{spec or 'default'}]", flush=True)
        out[name] = {"spec": spec or "default", **{k: v["overall"] for k, v in rep["sets"].items()}}
    if json_out:
        with open(json_out, "w") as fh:
            json.dump(out, fh, indent=2)


if __name__ == "__main__":
    main(sys.argv[1:])
