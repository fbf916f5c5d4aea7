"""``grasp-service eval wholebody``: whole-body grasps on a procedural scene set, the paper's table per profile.

The set (:func:`spots`): a table, a shelf unit at four heights, a wall cabinet, an open drawer, a sofa seat and
arm, a counter under a wall cabinet, a low stool and a footstool — object heights 0.1–1.9 m — with objects of the
held-out families (mug, wine glass, pan), each turned by a seeded yaw, and the hand alternating right/left. Every
profile runs on the same spots with the same seeds, so ``fast`` and ``paper`` start from the same ReachingField
draws and guiding hands and differ only in the optimiser; ``flex`` is the FLEX-like baseline of
:func:`service.core.wholebody.pipeline.synthesize_flex_like`. Two rows come from other rows' runs: ``fast_stages_1_2``
(fast's bodies before its contact stage) and ``paper_contact`` (paper's bodies after the same contact stage, the
like-for-like comparison with ``fast``; the ``paper`` row is the published result, timed without that stage). The
preview grid's paper tiles show the bodies after the contact stage (it moves only the grasping arm and fingers).
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from service.procedural import scenes

PROFILES = ("fast", "paper", "flex")
FAMILIES = ("mug", "wine_glass", "pan")
CONTACT_THRESHOLDS_MM = (1.0, 2.0, 3.0, 5.0)
PENETRATION_LIMIT_PCT = 0.7  # DESIGN §8, body–receptacle and hand–object
DERIVED_ROWS = {"fast_stages_1_2": "fast", "paper_contact": "paper"}  # rows measured in another profile's run


@dataclass
class Spot:
    name: str
    receptacle: trimesh.Trimesh
    object: trimesh.Trimesh
    family: str
    hand: str


def _spot_table() -> list[tuple[str, Callable[[], trimesh.Trimesh], float, str, tuple[float, float]]]:
    return [
        ("table_0.75", scenes.table, 0.75, "mug", (0.15, -0.22)),
        ("shelf_top_1.80", scenes.shelf_unit, 1.80, "wine_glass", (0.0, -0.08)),
        ("open_drawer_0.42", scenes.drawer_cabinet, 0.42, "mug", (0.0, -0.35)),
        ("wall_cabinet_1.47", scenes.wall_cabinet, 1.47, "mug", (0.0, -0.06)),
        ("sofa_seat_0.42", scenes.sofa, 0.42, "wine_glass", (0.2, -0.2)),
        ("footstool_0.08", lambda: scenes.stool(0.08, size=0.4), 0.08, "wine_glass", (0.0, 0.0)),
        ("shelf_0.90", scenes.shelf_unit, 0.90, "pan", (0.0, -0.05)),
        ("counter_overhang_0.90", scenes.counter_with_overhang, 0.90, "pan", (0.0, -0.12)),
        ("shelf_0.45", scenes.shelf_unit, 0.45, "wine_glass", (0.0, -0.08)),
        ("sofa_arm_0.62", scenes.sofa, 0.62, "mug", (0.8, -0.1)),
        ("shelf_1.35", scenes.shelf_unit, 1.35, "mug", (-0.1, -0.08)),
        ("stool_0.25", lambda: scenes.stool(0.25), 0.25, "mug", (0.0, 0.0)),
    ]


def _run_profile(name: str):
    """What the eval runs for a profile: ``paper`` with fast's contact stage appended, so that one run gives the
    published result (its stage 2) and, for a like-for-like comparison with ``fast``, the same stage after it;
    ``flex`` optimises with ``fast``."""
    from dataclasses import replace

    from service.core.wholebody.profiles import get_profile

    if name == "paper":
        return replace(get_profile("paper"), contact_iterations=get_profile("fast").contact_iterations)
    return get_profile("fast" if name == "flex" else name)


def spots(n: int, seed: int = 0) -> list[Spot]:
    """The first ``n`` spots (ordered so that any prefix mixes furniture and heights; past 12 the table cycles with
    new object instances and yaws)."""
    from service.procedural.objects import list_objects, make_object

    specs = {f: [s for s in list_objects(max(4, n), seed=0, families=[f]) if s.split == "test"] for f in FAMILIES}
    table = _spot_table()
    out = []
    for i in range(n):
        name, build, z, family, (x, y) = table[i % len(table)]
        spec = specs[family][(i // len(table) + i) % len(specs[family])]
        mesh = make_object(family, spec.seed).mesh
        yaw = np.random.default_rng([seed, i]).uniform(0.0, 2 * math.pi)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(yaw, [0, 0, 1]))
        out.append(Spot(name=name if i < len(table) else f"{name}#{i // len(table)}", receptacle=build(),
                        object=scenes.place(mesh, x, y, z), family=family, hand="right" if i % 2 == 0 else "left"))
    return out


def body_diversity_cm(bundle, samples, before_contact: bool = False) -> float:
    """Pose diversity of a spot's bodies (DESIGN §7, as for hands): aligned at the grasping wrist and its palm
    direction (the roll about it free), mean pairwise vertex distance. ``before_contact``: of the stage-2 bodies."""
    from service.core import metrics
    from service.core.bodies.hands import correspondence
    from service.core.bodies.joints import LEFT_WRIST, RIGHT_WRIST
    from service.core.grasp.pipeline import hand_spec

    if len(samples) < 2:
        return float("nan")
    d = [s.smplx_before_contact if before_contact else s.smplx for s in samples]
    body = bundle.bodies.get(d[0]["body_model"])
    params = {k: torch.as_tensor(np.array([x[k] for x in d]), dtype=torch.float32) for k in d[0]
              if k not in ("gender", "body_model")}
    with torch.no_grad():
        out = body(**params)
    side = samples[0].mano["side"]
    hand = out.vertices[:, correspondence(bundle.bodies.annotations(d[0]["body_model"]), side)].numpy()
    wrist = RIGHT_WRIST if side == "right" else LEFT_WRIST
    frames = metrics.palm_direction_frames(hand_spec(bundle).palm_direction(hand))
    return metrics.pose_diversity_cm(out.vertices.numpy(), out.joints[:, wrist].numpy(), frames)


def warm_caches(bundle, spot: Spot) -> float:
    """Build what the service caches by mesh content (the receptacle's ray scene and grid, its exact SDF, the
    prepared object and its grid) before the timed runs, as for meshes a running service has seen; returns ms."""
    from service.core.grasp.pipeline import prepare_object
    from service.core.wholebody.scene_data import exact_scene_sdf, object_grid, object_surface, obstacle_scene

    t = time.perf_counter()
    scene = obstacle_scene(bundle, spot.receptacle)
    _ = scene.distance_field
    exact_scene_sdf(bundle, scene)
    prepare_object(bundle, spot.object)
    object_grid(bundle, spot.object)
    object_surface(bundle, spot.object)
    return 1000.0 * (time.perf_counter() - t)


def run(profiles=PROFILES, n_configs: int = 12, samples: int = 2, seed: int = 0, refine: bool = True, log=print,
        bundle=None) -> dict:
    """Run every profile on the same spots; returns per-sample records, per-spot figures and the summary."""
    from tqdm import tqdm

    from service.core.bundle import ModelBundle
    from service.core.errors import CoreError, ModelUnavailable
    from service.core.wholebody.pipeline import synthesize_flex_like, synthesize_wholebody

    torch.set_num_threads(1)
    bundle = bundle or ModelBundle.load(torch_threads=1)
    spot_list = spots(n_configs, seed)
    records: list[dict] = []
    per_spot: list[dict] = []
    kept: dict[tuple[int, str], list] = {}
    skipped: dict[str, str] = {}
    if spot_list:  # a throwaway run loads the networks and warms torch before anything is timed
        warm_caches(bundle, spot_list[0])
        try:
            s0 = spot_list[0]
            synthesize_wholebody(bundle, s0.object, s0.receptacle, s0.hand, num_samples=1, seed=seed,
                                 max_iterations=2, refine=refine)
            if "flex" in profiles:
                synthesize_flex_like(bundle, s0.object, s0.receptacle, s0.hand, num_samples=1, seed=seed,
                                     max_iterations=2, initialisations=2, refine=refine)
        except CoreError:
            pass
    t_run = time.perf_counter()
    bar = tqdm(total=len(spot_list) * len(profiles), unit="run", desc="eval wholebody")
    for i, spot in enumerate(spot_list):
        cold_ms = warm_caches(bundle, spot)
        for prof in profiles:
            bar.set_postfix_str(f"{spot.name} {prof}")
            if prof in skipped:
                bar.update(1)
                continue
            fn = synthesize_flex_like if prof == "flex" else synthesize_wholebody
            try:
                res = fn(bundle, spot.object, spot.receptacle, spot.hand, num_samples=samples, seed=seed + i,
                         profile=_run_profile(prof), refine=refine)
            except ModelUnavailable as exc:
                skipped[prof] = exc.message
                log(f"skipping {prof}: {exc.message}")
                bar.update(1)
                continue
            except CoreError as exc:
                per_spot.append({"spot": spot.name, "profile": prof, "error": exc.code, "message": exc.message})
                bar.update(1)
                continue
            per_sample_s = res.timings["total_ms"] / 1000.0 / len(res.samples)
            cpu_s = res.timings["cpu_total_ms"] / 1000.0 / len(res.samples)
            contact_s = res.timings.get("optimisation_contact_ms", 0.0) / 1000.0 / len(res.samples)
            for s in res.samples:
                base = {"spot": spot.name, "hand": spot.hand, "family": spot.family, "time_s": per_sample_s,
                        "cpu_s": cpu_s,
                        "object_height_m": float(spot.object.bounds[:, 2].mean()),
                        "translated_back": s.translated_back}
                if prof == "paper":  # the published result is the run's stage 2; its time leaves the contact out
                    records.append({**base, "profile": "paper", "time_s": per_sample_s - contact_s,
                                    "cpu_s": cpu_s - contact_s, **s.metrics_before_contact})
                    records.append({**base, "profile": "paper_contact", **s.metrics})
                    continue
                records.append({**base, "profile": prof, **s.metrics})
                if s.metrics_before_contact is not None and prof == "fast":  # same run, stage-2 result
                    records.append({**base, "profile": "fast_stages_1_2", **s.metrics_before_contact})
            final = body_diversity_cm(bundle, res.samples)
            staged = res.samples[0].smplx_before_contact is not None
            derived = next((d for d, src in DERIVED_ROWS.items() if src == prof and staged), None)
            stage2 = body_diversity_cm(bundle, res.samples, before_contact=True) if derived else final
            per_spot.append({"spot": spot.name, "profile": prof, "diversity_cm": stage2 if prof == "paper" else final,
                             "time_s": per_sample_s, "cache_build_ms": cold_ms,
                             "timings_ms": res.timings, "iterations": res.iterations})
            if derived:  # the other row of the same run
                per_spot.append({"spot": spot.name, "profile": derived,
                                 "diversity_cm": final if prof == "paper" else stage2})
            kept[(i, prof)] = res.samples
            bar.update(1)
    bar.close()
    shown = [p for p in ("fast", "fast_stages_1_2", "paper", "paper_contact", "flex")
             if p in profiles or DERIVED_ROWS.get(p) in profiles]
    summary = summarise(records, per_spot, shown)
    networks = {a["id"]: a["sha256"] for a in bundle.describe() if a["kind"] == "network"}
    doc = {"summary": summary, "spots": per_spot, "records": records, "skipped": skipped,
           "networks": networks,
           "settings": {"configs": n_configs, "samples": samples, "seed": seed, "refine": refine, "torch_threads": 1,
                        "cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()),
                        "wall_s": time.perf_counter() - t_run}}
    return {"summary_doc": doc, "summary": summary, "samples": kept, "spots": spot_list, "profiles": profiles}


def summarise(records: list[dict], per_spot: list[dict], profiles) -> list[dict]:
    rows = []
    for prof in profiles:
        rs = [r for r in records if r["profile"] == prof]
        if not rs:
            continue
        src = DERIVED_ROWS.get(prof, prof)
        div = [p["diversity_cm"] for p in per_spot if p["profile"] == prof and "diversity_cm" in p
               and not math.isnan(p["diversity_cm"])]

        def mean(key: str, rs=rs) -> float:
            return float(np.mean([float(r[key]) for r in rs]))

        rows.append({
            "profile": prof, "samples": len(rs),
            "body_receptacle_penetration_pct": mean("body_receptacle_penetration_pct"),
            "hand_object_penetration_pct": mean("hand_object_penetration_pct"),
            "hand_object_contact_ratio": mean("hand_object_contact_ratio"),
            "body_diversity_cm": float(np.mean(div)) if div else float("nan"),
            "time_s_median": float(statistics.median(r["time_s"] for r in rs)),
            "cpu_s_median": float(statistics.median(r["cpu_s"] for r in rs)),
            "hand_match_error_mm": mean("hand_match_error_mm"),
            "abs_lowest_z_cm": float(np.mean([abs(r["lowest_vertex_z_m"]) * 100 for r in rs])),
            "touching_pct": 100.0 * mean("touching"),
            "failed_spots": sum(1 for p in per_spot if p["profile"] == src and "error" in p),
        })
    fast = next((r for r in rows if r["profile"] == "fast"), None)
    for r in rows:
        if fast is not None:
            r["time_ratio_vs_fast"] = r["time_s_median"] / fast["time_s_median"]
    return rows


def format_table(results: dict) -> str:
    cols = [("profile", "{}"), ("samples", "{}"), ("body_receptacle_penetration_pct", "{:.2f}"),
            ("hand_object_penetration_pct", "{:.2f}"), ("hand_object_contact_ratio", "{:.3f}"),
            ("body_diversity_cm", "{:.1f}"), ("time_s_median", "{:.2f}"), ("cpu_s_median", "{:.2f}"),
            ("time_ratio_vs_fast", "{:.1f}x"),
            ("hand_match_error_mm", "{:.2f}"), ("abs_lowest_z_cm", "{:.2f}"), ("touching_pct", "{:.0f}"),
            ("failed_spots", "{}")]
    heads = ["profile", "samples", "body-rec pen %", "hand-obj pen %", "contact", "body div cm", "time s (median)",
             "CPU s (median)", "vs fast", "hand match mm", "|lowest z| cm", "touching %", "failed spots"]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in results["summary"]:
        lines.append("| " + " | ".join(fmt.format(r.get(k, float("nan"))) for k, fmt in cols) + " |")
    s = results["summary_doc"]["settings"]
    lines.append(f"({s['configs']} configurations x {s['samples']} samples, seed {s['seed']}, 1 torch thread, "
                 f"{s['cpu_count']} CPUs, load average at the end {s['load_average'][0]:.1f}, "
                 f"wall {s['wall_s'] / 60:.1f} min)")
    return "\n".join(lines)


def contact_ceiling(n_configs: int = 6, samples: int = 2, seed: int = 0, bundle=None) -> dict:
    """How much hand–object contact the fast pipeline reaches when its guide is picked in hindsight: on the spots
    and seeds of :func:`run`, a body is optimised from *every* CGrasp candidate of each sample; per sample the
    chosen candidate's figures and the best contact of any candidate with both penetrations within the limit (an
    oracle, picking by the exact final metric); and the chosen results' contact ratio at several thresholds."""
    from scipy.stats import spearmanr
    from tqdm import tqdm

    from service.core.bodies.hands import correspondence
    from service.core.bundle import ModelBundle
    from service.core.grasp.pipeline import hand_spec, prepare_object
    from service.core.wholebody.pipeline import synthesize_wholebody

    torch.set_num_threads(1)
    bundle = bundle or ModelBundle.load(torch_threads=1)
    rows, chosen_sd = [], []
    t0 = time.perf_counter()
    for i, spot in enumerate(tqdm(spots(n_configs, seed), unit="spot", desc="contact ceiling")):
        warm_caches(bundle, spot)
        res = synthesize_wholebody(bundle, spot.object, spot.receptacle, spot.hand, num_samples=samples,
                                   seed=seed + i, every_candidate=True)
        gobj, _ = prepare_object(bundle, spot.object)
        hand_idx = correspondence(bundle.bodies.annotations(res.samples[0].smplx["body_model"]), spot.hand)
        k = res.samples[0].guide["candidates"]
        for s in range(samples):
            group = res.samples[s * k:(s + 1) * k]
            m = [g.metrics for g in group]
            within = [x["hand_object_contact_ratio"] for x in m
                      if max(x["hand_object_penetration_pct"], x["body_receptacle_penetration_pct"])
                      <= PENETRATION_LIMIT_PCT]
            j = next(c for c, g in enumerate(group) if g.guide["chosen"])
            chosen_sd.append(1000.0 * gobj.signed_distance(group[j].body_vertices[hand_idx], max_distance=0.02))
            rows.append({"spot": spot.name, "sample": s, "chosen": j,
                         "guide_contact": [g.guide["contact_ratio"] for g in group],
                         "contact": [x["hand_object_contact_ratio"] for x in m],
                         "hand_object_penetration_pct": [x["hand_object_penetration_pct"] for x in m],
                         "body_receptacle_penetration_pct": [x["body_receptacle_penetration_pct"] for x in m],
                         "best_contact_within_limits": max(within, default=0.0)})
    sd = np.stack(chosen_sd)
    spec = hand_spec(bundle)
    rest = trimesh.Trimesh(spec.right(betas=torch.zeros(1, 10)).vertices[0].detach().numpy(), spec.right.faces,
                           process=False)
    area = np.zeros(len(rest.vertices))  # a third of each adjacent face's area, in the rest hand
    np.add.at(area, rest.faces.ravel(), np.repeat(rest.area_faces / 3.0, 3))
    most = [int(np.argmax(r["guide_contact"])) for r in rows]  # the alternative ranking: the guide's own contact
    summary = {
        "samples": len(rows), "candidates": k,
        "chosen_contact": float(np.mean([r["contact"][r["chosen"]] for r in rows])),
        "chosen_hand_object_penetration_pct": float(np.mean([r["hand_object_penetration_pct"][r["chosen"]]
                                                             for r in rows])),
        "best_of_candidates_contact": float(np.mean([r["best_contact_within_limits"] for r in rows])),
        "best_single_sample_contact": float(max(r["best_contact_within_limits"] for r in rows)),
        "most_guide_contact": {
            "contact": float(np.mean([r["contact"][j] for r, j in zip(rows, most, strict=True)])),
            "hand_object_penetration_pct": float(np.mean([r["hand_object_penetration_pct"][j]
                                                          for r, j in zip(rows, most, strict=True)]))},
        "guide_to_final_contact_spearman": float(np.nanmean([spearmanr(r["guide_contact"], r["contact"])[0]
                                                             for r in rows])),
        "chosen_contact_by_threshold_mm": {f"{t:g}": float((sd <= t).mean()) for t in CONTACT_THRESHOLDS_MM},
        "chosen_contact_area_weighted": float(((sd <= 1.0) * area).sum(1).mean() / area.sum()),
        "hand_vertices": int(sd.shape[1]), "palmar_vertices": int(spec.inner.sum()),
        "palmar_area_fraction": float(area[spec.inner].sum() / area.sum()),
        "settings": {"configs": n_configs, "samples": samples, "seed": seed, "wall_s": time.perf_counter() - t0},
    }
    return {"summary": summary, "samples": rows}


def format_ceiling(doc: dict) -> str:
    s = doc["summary"]
    lines = [f"{r['spot']} #{r['sample']}: chosen {r['contact'][r['chosen']]:.3f} "
             f"({r['hand_object_penetration_pct'][r['chosen']]:.2f} %), best of {s['candidates']} within the limits "
             f"{r['best_contact_within_limits']:.3f}" for r in doc["samples"]]
    lines.append(f"{s['samples']} samples: contact {s['chosen_contact']:.3f} at hand–object penetration "
                 f"{s['chosen_hand_object_penetration_pct']:.2f} %; best of {s['candidates']} candidates with both "
                 f"penetrations <= {PENETRATION_LIMIT_PCT} % (picked in hindsight) "
                 f"{s['best_of_candidates_contact']:.3f}, best single sample {s['best_single_sample_contact']:.3f}")
    alt = s["most_guide_contact"]
    lines.append(f"choosing the candidate with the most contact of its own instead: {alt['contact']:.3f} at "
                 f"{alt['hand_object_penetration_pct']:.2f} % (rank correlation of a candidate's contact with its "
                 f"result's, within a sample: {s['guide_to_final_contact_spearman']:.2f})")
    lines.append("contact ratio by threshold: " + ", ".join(
        f"{t} mm {v:.3f}" for t, v in s["chosen_contact_by_threshold_mm"].items()))
    lines.append(f"weighted by vertex area: {s['chosen_contact_area_weighted']:.3f}; the hand has "
                 f"{s['palmar_vertices']} palmar vertices of {s['hand_vertices']} ({s['palmar_area_fraction']:.0%} "
                 f"of its area), and 0.3 is {round(0.3 * s['hand_vertices'])} vertices")
    return "\n".join(lines)


def render_grid(results: dict, path: Path, tile: int = 220) -> Path:
    """One row per spot, one tile (two views: side and front-diagonal) per profile, of each run's first sample."""
    from service.core.render import PALETTE, MeshItem, encode_png, render_views

    rows = []
    for i, spot in enumerate(results["spots"]):
        row = []
        for prof in results["profiles"]:
            samples = results["samples"].get((i, prof))
            if not samples:
                row.append(np.full((tile, 2 * tile, 3), 255, np.uint8))
                continue
            s = samples[0]
            items = [MeshItem(np.asarray(spot.receptacle.vertices), np.asarray(spot.receptacle.faces),
                              PALETTE["receptacle"]),
                     MeshItem(np.asarray(spot.object.vertices), np.asarray(spot.object.faces), PALETTE["object"]),
                     MeshItem(s.body_vertices, s.body_faces, PALETTE["body"])]
            img = render_views(items, views=((1.0, 0.25, 0.0), (-0.6, 0.35, 0.72)), size=tile, up="z")
            img[:3] = img[-3:] = 0  # thin separators
            row.append(img)
        rows.append(np.concatenate(row, 1))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(encode_png(np.concatenate(rows, 0)))
    return Path(path)
