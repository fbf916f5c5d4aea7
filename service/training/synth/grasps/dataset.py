"""A grasp dataset on disk: the objects of a split, ``grasps_<split>_<k>.npz`` shards and ``manifest_<split>.json``;
:func:`synthesize_dataset` writes one, :func:`load_grasps` reads a split back (checked against its manifest)."""

from __future__ import annotations

import json
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from service.core.checksums import sha256_file
from service.training.synth.grasps.config import GraspSynthConfig
from service.training.synth.grasps.fingers import FINGERS
from service.training.synth.grasps.force_closure import FC_MIN_EPSILON
from service.training.synth.grasps.hand_kit import HAND_ASSET
from service.training.synth.grasps.records import GraspRecord, ObjectResult, stack_records
from service.training.synth.grasps.shapes import SHAPE_NAMES
from service.training.synth.grasps.synthesizer import GraspSynthesizer

if TYPE_CHECKING:
    import trimesh


def select_objects(n: int, split: str, object_seed: int = 0, families: Sequence[str] | None = None) -> list:
    """The first ``n`` object specs of a split, round-robin over the families (catalogue v1's, or ``families``;
    deterministic)."""
    from service.procedural.objects import CATALOGUES, list_objects

    per_family: dict[str, list] = {f: [] for f in (CATALOGUES["v1"] if families is None else families)}
    n_per = 8
    while True:
        specs = [s for s in list_objects(n_per, seed=object_seed, families=list(per_family)) if s.split == split]
        for f in per_family:
            per_family[f] = [s for s in specs if s.family == f]
        avail = sum(len(v) for v in per_family.values())
        if avail >= n or n_per > 100_000:
            break
        n_per *= 2
    out, i = [], 0
    while len(out) < n and any(i < len(v) for v in per_family.values()):
        for f in per_family:
            if i < len(per_family[f]) and len(out) < n:
                out.append(per_family[f][i])
        i += 1
    return out


def _object_seed(seed: int, object_id: str) -> int:
    """The synthesis seed of one object: from the run's seed and the object's id, so objects are independent."""
    ss = np.random.SeedSequence([seed, zlib.crc32(object_id.encode())])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


@dataclass
class SynthesisRun:
    """What a run over a list of objects produced: the accepted records (``object_index`` into ``objects``), the
    manifest entries of the objects, the candidate and rejection counts, and the time spent."""

    records: list[GraspRecord] = field(default_factory=list)
    object_index: list[int] = field(default_factory=list)
    objects: list[dict] = field(default_factory=list)
    candidates: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    per_family: dict[str, int] = field(default_factory=dict)
    synthesis_s: float = 0.0
    stopped_early: bool = False
    skipped: list[str] = field(default_factory=list)  # objects not synthesised: not watertight


def synthesize_objects(synth: GraspSynthesizer, specs: Sequence, per_object: int, seed: int,
                       progress: Callable[[int], None] | None = None,
                       on_object: Callable[[str, ObjectResult], None] | None = None,
                       time_budget_s: float | None = None,
                       on_records: Callable[[SynthesisRun], None] | None = None) -> SynthesisRun:
    """Synthesise grasps for each object spec in turn, skipping objects that are not watertight; with
    ``time_budget_s``, stops after the object during which the budget ran out. ``on_records`` is called after
    each object (a writer may take the records away)."""
    from service.procedural.objects import generate

    t0 = time.perf_counter()
    run = SynthesisRun()
    for spec in specs:
        if time_budget_s is not None and time.perf_counter() - t0 > time_budget_s:
            run.stopped_early = True
            break
        obj = generate(spec)
        if not obj.mesh.is_watertight:  # an open sheet: the grid and the exact check assume a solid
            run.skipped.append(spec.object_id)
            continue
        t1 = time.perf_counter()
        res = synth.synthesize(obj.mesh, per_object, _object_seed(seed, spec.object_id), progress)
        run.synthesis_s += time.perf_counter() - t1
        run.candidates += res.candidates
        for key, val in res.rejected.items():
            run.rejected[key] = run.rejected.get(key, 0) + val
        run.objects.append({"object_id": spec.object_id, "family": spec.family, "index": spec.index,
                            "seed": spec.seed, "split": spec.split, "held_out_family": spec.held_out_family,
                            "accepted": len(res.grasps), "candidates": res.candidates,
                            "seconds": round(res.seconds, 3), "content_sha256": obj.content_hash()})
        run.per_family[spec.family] = run.per_family.get(spec.family, 0) + len(res.grasps)
        run.records.extend(res.grasps)
        run.object_index.extend([len(run.objects) - 1] * len(res.grasps))
        if on_object is not None:
            on_object(spec.object_id, res)
        if on_records is not None:
            on_records(run)
    return run


def write_shard(path: Path, records: Sequence[GraspRecord], object_index: Sequence[int]) -> dict:
    """One ``.npz`` of records (written to a temporary name, then renamed); its manifest entry."""
    arrays = stack_records(records)
    arrays["object_index"] = np.asarray(object_index, dtype=np.int32)
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)
    return {"path": path.name, "count": len(records), "sha256": sha256_file(path)}


def dataset_fields(synth: GraspSynthesizer) -> dict:
    """The manifest fields that describe how grasps were made (the same in every shard of a dataset)."""
    cfg, k = synth.cfg, synth.kit
    return {
        "hand": {"asset": HAND_ASSET, "side": "right", "betas": "zeros", "flat_hand_mean": True, "use_pca": False,
                 "palm_direction_vertices": list(k.palm_pair), "interaction_vertices": k.interaction_ids.tolist()},
        "criteria": {"max_penetration_m": cfg.max_penetration, "contact_m": cfg.contact, "friction": cfg.friction,
                     "fc_min_epsilon": FC_MIN_EPSILON, "fingers": "thumb + at least 2 others"},
        "shapes": list(SHAPE_NAMES),
        "fingers": list(FINGERS),
        "frame": ("object = objects.generate(spec).mesh (bbox-centred, z-up) posed by world = R·v + t with "
                  "object_rotation R (a random yaw), object_translation t; MANO parameters, palm/approach "
                  "directions and the interaction field are in that world frame"),
        "config": {key: (list(val) if isinstance(val, tuple) else val) for key, val in cfg.__dict__.items()},
    }


def synthesize_dataset(out_dir: str | Path, n_objects: int, per_object: int, split: str = "train", seed: int = 0,
                       object_seed: int = 0, shard_size: int = 4000, config: GraspSynthConfig | None = None,
                       command: str = "", progress: Callable[[int], None] | None = None,
                       on_object: Callable[[str, ObjectResult], None] | None = None,
                       time_budget_s: float | None = None, families: Sequence[str] | None = None) -> dict:
    """Synthesise grasps for ``n_objects`` objects of ``split`` and write ``grasps_<split>_<k>.npz`` shards plus
    ``manifest_<split>.json``; returns the manifest dict. With ``time_budget_s``, stops after the object during
    which the budget ran out (the manifest says so: ``complete`` false, ``n_objects`` the objects done)."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    synth = GraspSynthesizer(config=config or GraspSynthConfig())
    specs = select_objects(n_objects, split, object_seed, families)
    shards: list[dict] = []

    def flush(run: SynthesisRun, final: bool = False) -> None:
        if run.records and (final or len(run.records) >= shard_size):
            shards.append(write_shard(out / f"grasps_{split}_{len(shards):03d}.npz", run.records, run.object_index))
            run.records.clear()
            run.object_index.clear()

    run = synthesize_objects(synth, specs, per_object, seed, progress, on_object, time_budget_s, on_records=flush)
    flush(run, final=True)
    total = sum(s["count"] for s in shards)
    elapsed = time.perf_counter() - t0
    manifest = {
        "format": "grasp-synth-v1",
        "split": split,
        "command": command,
        "seed": seed,
        "object_seed": object_seed,
        "n_objects": len(run.objects),
        "n_objects_requested": n_objects,
        "complete": not run.stopped_early,
        "per_object": per_object,
        "count": total,
        "candidates": run.candidates,
        "acceptance_rate": total / max(run.candidates, 1),
        "rejected": run.rejected,
        "per_family": run.per_family,
        "timings": {"total_s": round(elapsed, 2), "synthesis_s": round(run.synthesis_s, 2),
                    "accepted_per_minute": round(60 * total / max(elapsed, 1e-9), 2)},
        "shards": shards,
        "objects": run.objects,
        "skipped_not_watertight": run.skipped,
        **dataset_fields(synth),
    }
    (out / f"manifest_{split}.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def load_grasps(directory: str | Path, split: str) -> tuple[dict[str, np.ndarray], dict]:
    """All shards of one split concatenated (arrays keyed as in :data:`SHARD_ARRAYS` plus ``object_index``) and the
    manifest. Checks each shard's sha256 and count against the manifest."""
    d = Path(directory)
    manifest = json.loads((d / f"manifest_{split}.json").read_text())
    parts = []
    for shard in manifest["shards"]:
        path = d / shard["path"]
        if sha256_file(path) != shard["sha256"]:
            raise ValueError(f"{path}: sha256 does not match the manifest")
        with np.load(path, allow_pickle=False) as z:
            arrays = {key: z[key] for key in z.files}
        if len(arrays["global_orient"]) != shard["count"]:
            raise ValueError(f"{path}: {len(arrays['global_orient'])} grasps, manifest says {shard['count']}")
        arrays["object_index"] = arrays["object_index"] + shard.get("object_offset", 0)
        parts.append(arrays)
    if not parts:
        return {}, manifest
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}, manifest


def object_mesh(manifest: dict, object_index: int) -> trimesh.Trimesh:
    """The mesh of the manifest's object ``object_index`` as the synthesiser generated it (bbox-centred, before the
    random yaw each grasp records in ``object_rotation``)."""
    from service.procedural.catalogue import resolve_spec
    from service.procedural.objects import generate

    return generate(resolve_spec(manifest["objects"][object_index]["object_id"], manifest["object_seed"])).mesh
