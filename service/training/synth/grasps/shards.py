"""A large grasp dataset made in resumable, seeded shards, and the split manifest that gathers them.

Shard K of a split holds that split's instances K·m … (K+1)·m − 1 of every solid family of the chosen object
catalogue (m = ``per_family``), so two shards never share an object, whichever families a later shard adds.
Each shard is written as ``shards/<split>_<K>.npz`` and then ``shards/<split>_<K>.json`` (its manifest, with the
npz's sha256); a shard whose manifest is there and matches is done and skipped on a rerun, anything else is made
again. Runs in several
processes take disjoint shard ranges. :func:`index_shards` writes ``manifest_<split>.json`` over the finished
shards, which :func:`~service.training.synth.grasps.dataset.load_grasps` reads like any other.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import numpy as np
import trimesh

from service.core.checksums import sha256_file
from service.training.synth.grasps.config import GraspSynthConfig
from service.training.synth.grasps.dataset import dataset_fields, object_mesh, synthesize_objects, write_shard
from service.training.synth.grasps.records import ObjectResult
from service.training.synth.grasps.synthesizer import GraspSynthesizer

SHARD_DIR = "shards"
SHARD_FORMAT = "grasp-shard-v1"


def shard_specs(shard: int, per_family: int, split: str = "train", object_seed: int = 0,
                families: Sequence[str] | None = None, catalogue: str = "v1") -> list:
    """The object specs of one shard: the split's instances ``shard·per_family`` … of every solid family of
    ``catalogue`` (or of ``families``), family by family."""
    from service.procedural.objects import CATALOGUES, SURFACE_FAMILIES, list_objects

    fams = [f for f in (CATALOGUES[catalogue] if families is None else families) if f not in SURFACE_FAMILIES]
    lo = shard * per_family
    return [s for s in list_objects(lo + per_family, seed=object_seed, families=fams)
            if s.index >= lo and s.split == split]


def shard_paths(out: Path, split: str, shard: int) -> tuple[Path, Path]:
    """The shard's arrays and manifest."""
    stem = Path(out) / SHARD_DIR / f"{split}_{shard:04d}"
    return stem.with_suffix(".npz"), stem.with_suffix(".json")


def finished_shard(out: Path, split: str, shard: int) -> dict | None:
    """The shard's manifest if the shard is complete and its arrays match it, else None."""
    npz, meta = shard_paths(out, split, shard)
    try:
        manifest = json.loads(meta.read_text())
    except (OSError, ValueError):
        return None
    if manifest.get("format") != SHARD_FORMAT:
        return None
    if manifest["count"] == 0:
        return manifest
    return manifest if npz.is_file() and sha256_file(npz) == manifest["sha256"] else None


def shard_objects(out: str | Path, shard: int, split: str = "train", objects: int | None = None
                  ) -> Iterator[tuple[dict, trimesh.Trimesh, np.ndarray, dict[str, np.ndarray]]]:
    """Per object of a shard that has grasps (the first ``objects`` only, if given): its manifest entry, its mesh
    (:func:`~service.training.synth.grasps.dataset.object_mesh`), the rows of its grasps and the shard's arrays."""
    npz, meta = shard_paths(Path(out), split, shard)
    manifest = json.loads(meta.read_text())
    with np.load(npz, allow_pickle=False) as z:
        arrays = {key: z[key] for key in z.files}
    for o in np.unique(arrays["object_index"])[:objects]:
        yield manifest["objects"][o], object_mesh(manifest, int(o)), np.flatnonzero(arrays["object_index"] == o), \
            arrays


def synthesize_shard(out: str | Path, shard: int, per_family: int, per_object: int, split: str = "train",
                     seed: int = 0, object_seed: int = 0, config: GraspSynthConfig | None = None,
                     families: Sequence[str] | None = None, command: str = "", catalogue: str = "v1",
                     synth: GraspSynthesizer | None = None, progress: Callable[[int], None] | None = None,
                     on_object: Callable[[str, ObjectResult], None] | None = None) -> dict:
    """Make one shard (its objects, then arrays and manifest, each written atomically); returns its manifest."""
    t0 = time.perf_counter()
    synth = synth or GraspSynthesizer(config=config or GraspSynthConfig())
    specs = shard_specs(shard, per_family, split, object_seed, families, catalogue)
    run = synthesize_objects(synth, specs, per_object, seed, progress, on_object)
    npz, meta = shard_paths(Path(out), split, shard)
    npz.parent.mkdir(parents=True, exist_ok=True)
    entry = write_shard(npz, run.records, run.object_index) if run.records else {"count": 0, "sha256": None}
    manifest = {
        "format": SHARD_FORMAT,
        "split": split,
        "shard": shard,
        "per_family": per_family,
        "per_object": per_object,
        "seed": seed,
        "object_seed": object_seed,
        "catalogue": catalogue,
        "families": sorted({s.family for s in specs}),
        "command": command,
        "count": entry["count"],
        "sha256": entry["sha256"],
        "candidates": run.candidates,
        "rejected": run.rejected,
        "per_family_accepted": run.per_family,
        "seconds": round(time.perf_counter() - t0, 2),
        "synthesis_s": round(run.synthesis_s, 2),
        "objects": run.objects,
        "skipped_not_watertight": run.skipped,
        **dataset_fields(synth),
    }
    tmp = meta.with_name(meta.name + ".partial")
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    tmp.replace(meta)
    return manifest


def synthesize_shards(out: str | Path, shards: Iterable[int], per_family: int, per_object: int,
                      split: str = "train", seed: int = 0, object_seed: int = 0,
                      config: GraspSynthConfig | None = None, families: Sequence[str] | None = None,
                      command: str = "", catalogue: str = "v1", time_budget_s: float | None = None,
                      on_shard: Callable[[int, dict, bool], None] | None = None,
                      progress: Callable[[int], None] | None = None) -> list[int]:
    """Make the shards not yet finished, in order, until ``time_budget_s`` runs out (checked between shards);
    ``on_shard(k, manifest, skipped)`` after each. Returns the shards made in this call."""
    t0 = time.perf_counter()
    synth = GraspSynthesizer(config=config or GraspSynthConfig())
    made = []
    for k in shards:
        done = finished_shard(Path(out), split, k)
        if done is None:
            if time_budget_s is not None and time.perf_counter() - t0 > time_budget_s:
                break
            done = synthesize_shard(out, k, per_family, per_object, split, seed, object_seed, families=families,
                                    command=command, catalogue=catalogue, synth=synth, progress=progress)
            made.append(k)
        if on_shard is not None:
            on_shard(k, done, k not in made)
    return made


_SAME_IN_EVERY_SHARD = ("per_family", "per_object", "seed", "object_seed", "hand", "criteria", "shapes", "fingers",
                        "config")


def index_shards(out: str | Path, split: str = "train", command: str = "") -> dict:
    """Write ``manifest_<split>.json`` over the finished shards of ``out`` (in shard order); returns it. Shards made
    with other settings than the first are refused."""
    out = Path(out)
    found = sorted(int(p.stem.rsplit("_", 1)[1]) for p in (out / SHARD_DIR).glob(f"{split}_*.json")
                    if p.stem.rsplit("_", 1)[1].isdigit())
    shards, objects, rejected, per_family = [], [], {}, {}
    first, candidates, seconds, unfinished, commands, skipped = None, 0, 0.0, [], set(), []
    for k in found:
        m = finished_shard(out, split, k)
        if m is None:
            unfinished.append(k)
            continue
        if first is None:
            first = m
        differ = [key for key in _SAME_IN_EVERY_SHARD if m[key] != first[key]]
        if differ:
            raise ValueError(f"shard {k} was made with other settings than shard {first['shard']}: {differ}")
        if m["count"]:
            shards.append({"path": f"{SHARD_DIR}/{split}_{k:04d}.npz", "count": m["count"], "sha256": m["sha256"],
                           "object_offset": len(objects), "shard": k})
        objects.extend(m["objects"])
        commands.add(m["command"])
        skipped.extend(m.get("skipped_not_watertight", []))
        candidates += m["candidates"]
        seconds += m["seconds"]
        for key, val in m["rejected"].items():
            rejected[key] = rejected.get(key, 0) + val
        for key, val in m["per_family_accepted"].items():
            per_family[key] = per_family.get(key, 0) + val
    if first is None:
        raise FileNotFoundError(f"no finished {split} shards under {out / SHARD_DIR}")
    total = sum(s["count"] for s in shards)
    manifest = {
        "format": "grasp-synth-v1",
        "split": split,
        "command": command,
        "made_in_shards": {"per_family": first["per_family"], "shards": [s["shard"] for s in shards],
                           "unfinished": unfinished, "commands": sorted(commands)},
        "seed": first["seed"],
        "object_seed": first["object_seed"],
        "n_objects": len(objects),
        "n_objects_with_grasps": sum(1 for o in objects if o["accepted"] > 0),
        "complete": not unfinished,
        "per_object": first["per_object"],
        "count": total,
        "candidates": candidates,
        "acceptance_rate": total / max(candidates, 1),
        "rejected": rejected,
        "per_family": per_family,
        "timings": {"synthesis_s": round(seconds, 2), "accepted_per_minute": round(60 * total / max(seconds, 1e-9), 2)},
        "shards": shards,
        "objects": objects,
        "skipped_not_watertight": skipped,
        **{key: first[key] for key in ("hand", "criteria", "shapes", "fingers", "frame", "config")},
    }
    (out / f"manifest_{split}.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest
