"""Counts of a contract fuzzing run from schemathesis's NDJSON report: cases per phase, responses by status class,
and per check how many cases it passed and failed. ``python -m tests.contract.summarize REPORT.ndjson``"""

from __future__ import annotations

import json
import sys
from collections import Counter, defaultdict
from pathlib import Path


def summarize(path: Path) -> dict:
    """Cases (unique ids) per phase, responses per status class, and per check its outcomes."""
    cases: dict[str, set[str]] = defaultdict(set)
    checks: dict[str, Counter] = defaultdict(Counter)
    statuses: Counter = Counter()
    seen_responses: set[str] = set()
    for line in path.read_text().splitlines():
        event = json.loads(line)
        finished = event.get("ScenarioFinished")
        if not finished:
            continue
        recorder = finished["recorder"]
        cases[finished["phase"]].update(recorder.get("cases", ()))  # (a skipped scenario records none)
        for results in recorder.get("checks", {}).values():
            for result in results:
                checks[result["name"]][result["status"]] += 1
        for case_id, interaction in recorder.get("interactions", {}).items():
            response = interaction.get("response") or {}
            if case_id not in seen_responses and "status_code" in response:
                seen_responses.add(case_id)
                statuses[f"{response['status_code'] // 100}xx"] += 1
    return {"cases": {phase: len(ids) for phase, ids in cases.items()},
            "cases_total": sum(len(ids) for ids in cases.values()),
            "responses": dict(sorted(statuses.items())),
            "checks": {name: dict(counts) for name, counts in sorted(checks.items())}}


def main() -> None:
    out = summarize(Path(sys.argv[1]))
    print(f"cases: {out['cases_total']} ({', '.join(f'{k} {v}' for k, v in out['cases'].items())})")
    print(f"responses: {', '.join(f'{k} {v}' for k, v in out['responses'].items())}")
    width = max(map(len, out["checks"]))
    for name, counts in out["checks"].items():
        print(f"  {name:<{width}}  " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))


if __name__ == "__main__":
    main()
