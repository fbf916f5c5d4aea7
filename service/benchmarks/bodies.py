"""Body-model timings: SMPL-X and MANO forward and forward+backward per iteration (median), at a few batch sizes."""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch


def _time(fn, repeats: int, warmup: int = 10) -> float:
    """Median milliseconds per call (robust to other load on a shared machine)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2] * 1000.0


def run(asset_id: str = "standin-smplx-neutral", hand_id: str = "standin-mano-right", batches: Sequence[int] = (1, 16),
        repeats: int = 100) -> list[dict]:
    from service.core.bodies import assets
    from service.core.bodies.models import ManoHand, SmplxBody

    body = SmplxBody(assets.find(asset_id))
    hand = ManoHand(assets.find(hand_id))
    rows = []
    for model, spec, name in ((body, {"betas": 10, "global_orient": 3, "body_pose": 63, "left_hand_pose": 45,
                                      "right_hand_pose": 45, "transl": 3}, asset_id),
                              (hand, {"betas": 10, "global_orient": 3, "hand_pose": 45, "transl": 3}, hand_id)):
        for b in batches:
            params = {k: torch.zeros(b, n, requires_grad=True) for k, n in spec.items()}

            def step(model=model, params=params):
                out = model(**params)
                ((out.vertices ** 2).sum() + (out.joints ** 2).sum()).backward()

            def forward(model=model, params=params):
                with torch.no_grad():
                    model(**params)

            rows.append({"model": name, "batch": b, "vertices": int(model.model.v_template.shape[0]),
                         "forward_ms": round(_time(forward, repeats), 2),
                         "forward_backward_ms": round(_time(step, repeats), 2), "threads": torch.get_num_threads()})
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [f"{'model':<24} {'batch':>5} {'verts':>6} {'fwd ms':>8} {'fwd+bwd ms':>11} {'threads':>7}"]
    for r in rows:
        lines.append(f"{r['model']:<24} {r['batch']:>5} {r['vertices']:>6} {r['forward_ms']:>8.2f} "
                     f"{r['forward_backward_ms']:>11.2f} {r['threads']:>7}")
    return "\n".join(lines)
