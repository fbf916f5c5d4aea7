"""Two checkouts side by side: each benchmark run in the old tree, then in the new one, alternating for ``rounds``
rounds, then the medians and their ratio. For a change that should not move speed (issue 16's layout).

    python benchmarks/side_by_side.py OLD_TREE NEW_TREE OUT_JSON [ROUNDS] [grasp,reaching-field,reaching-body,wholebody]

Each tree runs its own ``grasp-service`` (``PYTHONPATH`` set to the tree; ``PYTHON`` names the interpreter, the
running one by default) with one torch thread; the machine should be otherwise idle. ``SIDE_BY_SIDE_KEEP=DIR`` also
keeps every run's own JSON document there (``DIR/<side>_<benchmark>_<round>.json``: the eval's quality figures, to
compare them old against new).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path


def run(tree: str, args: list[str]) -> dict:
    """One command of the tree's CLI with ``--json-out``; its JSON document."""
    env = {**os.environ, "PYTHONPATH": tree, "GRASP_TORCH_THREADS": "1"}
    out = Path(tempfile.mkdtemp()) / "out.json"
    cmd = [os.environ.get("PYTHON", sys.executable), "-c", "from service.cli import main; main()", *args,
           "--json-out", str(out)]
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"failed: {' '.join(args)} in {tree}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    return json.loads(out.read_text())


def grasp(doc: dict) -> dict[str, float]:
    return {f"grasp n={r['grasps']} polish={r['polish']} server ms": r["server_ms_median"] for r in doc["runs"]}


def field(doc: dict) -> dict[str, float]:
    return {f"field {r['scene']} {r['faces']}f cached ms": r["cached_ms"] for r in doc["rows"]}


def body(doc: list) -> dict[str, float]:
    return {f"reaching-body n={r['bodies']} correct={r['correct']} cpu ms": r["process_cpu_ms_median"] for r in doc}


def wholebody(doc: dict) -> dict[str, float]:
    return {f"wholebody {r['profile']} {k}": r[k] for r in doc["summary"] for k in ("time_s_median", "cpu_s_median")}


BENCHES: dict[str, tuple[list[str], Callable[..., dict[str, float]]]] = {
    "grasp": (["bench", "grasp", "--repeats", "9"], grasp),
    "reaching-field": (["bench", "reaching-field", "--repeats", "15"], field),
    "reaching-body": (["bench", "reaching-body", "--repeats", "15"], body),
    "wholebody": (["eval", "wholebody", "--profile", "fast", "--configs", "6", "--samples", "2"], wholebody),
}


def main() -> None:
    old, new, out = sys.argv[1:4]
    rounds = int(sys.argv[4]) if len(sys.argv) > 4 else 2
    names = sys.argv[5].split(",") if len(sys.argv) > 5 else list(BENCHES)
    raw: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
    for r in range(rounds):
        for name in names:
            args, parse = BENCHES[name]
            for side, tree in (("old", old), ("new", new)):
                t0 = time.perf_counter()
                doc = run(tree, args)
                if os.environ.get("SIDE_BY_SIDE_KEEP"):
                    keep = Path(os.environ["SIDE_BY_SIDE_KEEP"])
                    keep.mkdir(parents=True, exist_ok=True)
                    (keep / f"{side}_{name}_{r}.json").write_text(json.dumps(doc, indent=1) + "\n")
                for key, value in parse(doc).items():
                    raw[side].setdefault(key, []).append(value)
                print(f"round {r} {side} {name} {time.perf_counter() - t0:.0f} s", flush=True)
    rows = [(k, statistics.median(raw["old"][k]), statistics.median(raw["new"][k])) for k in raw["old"]]
    print("| benchmark | old | new | new/old |\n|---|---|---|---|")
    for key, o, n in rows:
        print(f"| {key} | {o:.3f} | {n:.3f} | {n / o:.2f} |")
    Path(out).write_text(json.dumps({"old": old, "new": new, "rounds": rounds, "raw": raw}, indent=1) + "\n")


if __name__ == "__main__":
    main()
