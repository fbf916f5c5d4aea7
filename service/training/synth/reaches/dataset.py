"""A reach dataset on disk: splits by target, shards per split and ``manifest.json``; :func:`generate` makes one
batch after another until the count is reached, :func:`load_split` reads a split back."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from service.core.bodies import assets as body_assets
from service.core.checksums import sha256_file
from service.training.synth.reaches.config import (
    ARM_STYLES,
    GENDERS,
    HEIGHT_BANDS,
    HEIGHT_RANGE,
    STYLES,
    ReachSynthConfig,
    height_band,
)
from service.training.synth.reaches.records import RECORD_FIELDS
from service.training.synth.reaches.synthesis import synthesise_batch

SPLITS = (("train", 0.9), ("val", 0.05), ("test", 0.05))


def split_of(seed: int, target_id: np.ndarray) -> np.ndarray:
    """Split index per target (all records of a target, kept starts and mirrors, share a split): a hash."""
    out = np.empty(len(target_id), dtype=np.int64)
    edges = np.cumsum([f for _, f in SPLITS])
    for i, t in enumerate(np.asarray(target_id)):
        h = hashlib.blake2b(f"{seed}:{int(t)}".encode(), digest_size=8).digest()
        u = int.from_bytes(h, "little") / 2**64
        out[i] = int(np.searchsorted(edges, u, side="right"))
    return np.minimum(out, len(SPLITS) - 1)


@dataclass
class _ShardWriter:
    """Buffers one split's records and writes them as numbered shards of ``shard_size``."""

    out: Path
    split: str
    shard_size: int
    buffer: dict = field(default_factory=dict)
    files: list = field(default_factory=list)
    count: int = 0

    def add(self, rec: dict[str, np.ndarray]) -> None:
        for k in RECORD_FIELDS:
            self.buffer.setdefault(k, []).append(rec[k])
        self.count += len(rec["height"])
        while self._buffered() >= self.shard_size:
            self._flush(self.shard_size)

    def _buffered(self) -> int:
        return sum(len(x) for x in self.buffer.get("height", []))

    def _flush(self, n: int | None = None) -> None:
        if not self._buffered():
            return
        data = {k: np.concatenate(v) for k, v in self.buffer.items()}
        n = n or len(data["height"])
        path = self.out / self.split / f"{self.split}_{len(self.files):04d}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **{k: v[:n] for k, v in data.items()})
        self.files.append({"file": str(path.relative_to(self.out)), "records": n})
        self.buffer = {k: [v[n:]] for k, v in data.items()}

    def close(self) -> None:
        self._flush()


def generate(count: int, out: Path, seed: int = 0, cfg: ReachSynthConfig | None = None, shard_size: int = 8000,
             time_limit_s: float | None = None, progress: bool = True, command: str | None = None,
             max_batches: int | None = None) -> dict:
    """Generate at least ``count`` bodies (right reaches and their mirrors; stops early at ``time_limit_s``),
    write shards per split and ``manifest.json`` into ``out``; returns the manifest."""
    from tqdm import tqdm

    cfg = cfg or ReachSynthConfig()
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    writers = [_ShardWriter(out, name, shard_size) for name, _ in SPLITS]
    t0 = time.time()
    totals = {"candidates": 0, "passed": 0, "kept_right": 0, "targets": 0, "targets_with_reach": 0}
    fail_counts: dict[str, int] = {}
    by_style = {"tried": dict.fromkeys(STYLES, 0), "passed": dict.fromkeys(STYLES, 0)}
    tgt_band = np.zeros(len(HEIGHT_BANDS), dtype=int)
    tgt_band_ok = np.zeros(len(HEIGHT_BANDS), dtype=int)
    counts = {name: {"right": 0, "left": 0, "bands": {b[2]: 0 for b in HEIGHT_BANDS}, "styles": dict.fromkeys(STYLES,
              0)} for name, _ in SPLITS}
    made = 0
    batch_i = 0
    stopped = "count reached"
    bar = tqdm(total=count, unit="body", disable=not progress, smoothing=0.1)
    batch_times = []
    while made < count:
        if time_limit_s is not None and time.time() - t0 > time_limit_s:
            stopped = "time limit"
            break
        if max_batches is not None and batch_i >= max_batches:
            stopped = "batch limit"
            break
        rng = np.random.default_rng([seed, batch_i])
        tb = time.time()
        rec, st = synthesise_batch(rng, cfg, target_offset=batch_i * cfg.targets_per_batch)
        batch_times.append(time.time() - tb)
        batch_i += 1
        n_right = st["kept_right"]
        # keep whole (right, left) pairs and stop at the count
        take = min(n_right, (count - made + 1) // 2)
        sel = np.concatenate([np.arange(take), n_right + np.arange(take)])
        rec = {k: v[sel] for k, v in rec.items()}
        for k in totals:
            totals[k] += st[k]
        for k, v in st["fail_counts"].items():
            fail_counts[k] = fail_counts.get(k, 0) + v
        for s in STYLES:
            by_style["tried"][s] += st["tried_by_style"][s]
            by_style["passed"][s] += st["passed_by_style"][s]
        tgt_band += np.array(st["targets_by_band"])
        tgt_band_ok += np.array(st["targets_reached_by_band"])
        split = split_of(seed, rec["target_id"])
        bands = height_band(rec["height"])
        for si, (name, _) in enumerate(SPLITS):
            m = split == si
            if not m.any():
                continue
            part = {k: v[m] for k, v in rec.items()}
            writers[si].add(part)
            c = counts[name]
            c["right"] += int((part["grasp_type"] == 0).sum())
            c["left"] += int((part["grasp_type"] == 1).sum())
            for bi, b in enumerate(HEIGHT_BANDS):
                c["bands"][b[2]] += int((bands[m] == bi).sum())
            for i, s in enumerate(STYLES):
                c["styles"][s] += int((part["style"] == i).sum())
        made += len(sel)
        bar.update(len(sel))
        bar.set_postfix(accept=f"{totals['passed'] / max(1, totals['candidates']):.2f}",
                        s_per_batch=f"{np.mean(batch_times):.0f}")
    bar.close()
    for w in writers:
        w.close()
    elapsed = time.time() - t0
    manifest = {
        "what": "synthetic CReach reaching bodies (stand-in SMPL-X), canonical frame: y-up, floor y=0, facing +z, "
                "reaching wrist at x=z=0",
        "command": command,
        "seed": seed,
        "count_requested": count,
        "count": made,
        "stopped": stopped,
        "config": asdict(cfg),
        "body_model": "standin-smplx (female, male)",
        "body_files_sha256": {name: sha256_file(body_assets.STANDIN_DIR / name)
                              for name in ("smplx/SMPLX_FEMALE.npz", "smplx/SMPLX_MALE.npz", "annotations.json")},
        "fields": {k: list(v) for k, v in RECORD_FIELDS.items()},
        "condition_order": ["height", "direction_x", "direction_y", "direction_z", *[f"beta{i}" for i in range(10)],
                            "grasp_type"],
        "styles": list(STYLES),
        "arm_styles": list(ARM_STYLES),
        "genders": list(GENDERS),
        "height_bands": [{"name": b[2], "from_m": b[0], "to_m": min(b[1], HEIGHT_RANGE[1])} for b in HEIGHT_BANDS],
        "splits": {name: {**counts[name], "count": counts[name]["right"] + counts[name]["left"],
                          "shards": writers[i].files} for i, (name, _) in enumerate(SPLITS)},
        "acceptance": {
            **totals,
            "candidate_acceptance": totals["passed"] / max(1, totals["candidates"]),
            "target_acceptance": totals["targets_with_reach"] / max(1, totals["targets"]),
            "fail_counts": fail_counts,
            "by_style": by_style,
            "targets_by_band": dict(zip([b[2] for b in HEIGHT_BANDS], tgt_band.tolist(), strict=True)),
            "targets_reached_by_band": dict(zip([b[2] for b in HEIGHT_BANDS], tgt_band_ok.tolist(), strict=True)),
        },
        "timing": {
            "elapsed_s": elapsed, "batches": batch_i,
            "mean_batch_s": float(np.mean(batch_times)) if batch_times else None,
            "bodies_per_s": made / max(elapsed, 1e-9),
            "candidates_per_s": totals["candidates"] / max(elapsed, 1e-9),
            "threads": cfg.threads,
        },
        "tolerances": {"wrist_m": cfg.wrist_tol_m, "direction_deg": cfg.direction_tol_deg,
                       "gaze_deg": cfg.gaze_tol_deg, "limit_rad": cfg.limit_tol_rad,
                       "floor_contact_m": cfg.floor_contact_m, "com_margin_m": cfg.com_margin_m,
                       "max_lean_deg": cfg.max_lean_deg},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def load_split(root: Path, split: str) -> dict[str, np.ndarray]:
    """All records of one split of a dataset written by :func:`generate`."""
    root = Path(root)
    manifest = json.loads((root / "manifest.json").read_text())
    parts = [np.load(root / s["file"]) for s in manifest["splits"][split]["shards"]]
    if not parts:
        return {k: np.zeros((0, *shape)) for k, shape in RECORD_FIELDS.items()}
    return {k: np.concatenate([p[k] for p in parts]) for k in RECORD_FIELDS}
