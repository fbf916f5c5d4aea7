"""``grasp-service eval wholebody``: whole-body grasps on a procedural scene set, the paper's table per profile.

The set (:func:`spots`): a table, a shelf unit at four heights, a wall cabinet, an open drawer, a sofa seat and
arm, a counter under a wall cabinet, a low stool and a footstool — object heights 0.1–1.9 m — with objects of the
held-out families (mug, wine glass, pan), each turned by a seeded yaw, and the hand alternating right/left. Every
profile runs on the same spots with the same seeds, so ``fast`` and ``paper`` start from the same ReachingField
draws and guiding hands and differ only in the optimiser; ``flex`` is the FLEX-like baseline of
:func:`service.training.eval.flex_like.synthesize_flex_like`. Two rows come from other rows' runs (:func:`staged_run`
measures both of a run's bodies): ``fast_stages_1_2`` (fast's bodies before its contact stage) and ``paper_contact``
(paper's bodies after the same contact stage, the like-for-like comparison with ``fast``; the ``paper`` row is the
published result, timed without that stage). The preview grid's paper tiles show the bodies after the contact stage
(it moves only the grasping arm and fingers).
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import trimesh

from service.procedural import scenes

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle
    from service.core.wholebody.pipeline import WholeBodyResult
    from service.core.wholebody.profiles import Profile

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


def body_diversity_cm(bundle: ModelBundle, bodies: list[dict], side: str) -> float:
    """Pose diversity of a spot's bodies (world SMPL-X parameters; DESIGN §7, as for hands): aligned at the
    grasping wrist and its palm direction (the roll about it free), mean pairwise vertex distance."""
    from service.core import metrics
    from service.core.bodies.hands import correspondence
    from service.core.bodies.joints import WRIST
    from service.core.grasp.hand import hand_spec

    if len(bodies) < 2:
        return float("nan")
    body_model = bodies[0]["body_model"]
    params = {k: torch.as_tensor(np.array([x[k] for x in bodies]), dtype=torch.float32) for k in bodies[0]
              if k not in ("gender", "body_model")}
    with torch.no_grad():
        out = bundle.bodies.get(body_model)(**params)
    hand = out.vertices[:, correspondence(bundle.bodies.annotations(body_model), side)].numpy()
    frames = metrics.palm_direction_frames(hand_spec(bundle).palm_direction(hand))
    return metrics.pose_diversity_cm(out.vertices.numpy(), out.joints[:, WRIST[side]].numpy(), frames)


def staged_run(bundle: ModelBundle, object_mesh: trimesh.Trimesh, receptacle_mesh: trimesh.Trimesh, hand: str, *,
               num_samples: int, seed: int, profile: str | Profile, refine: bool = True
               ) -> tuple[WholeBodyResult, list[tuple[dict, dict]]]:
    """:func:`~service.core.wholebody.pipeline.synthesize_wholebody`'s run, and for each sample its body after
    stage 2 (the contact stage's input), measured the same way: (result, [(metrics, SMPL-X parameters)])."""
    from service.core.wholebody.guides import CANDIDATES_PER_SAMPLE
    from service.core.wholebody.pipeline import WholeBodyRun, check_request, smplx_dict
    from service.core.wholebody.profiles import get_profile

    check_request(hand, num_samples)
    profile = get_profile(profile)
    run = WholeBodyRun(bundle, object_mesh, hand)
    dirs, hor, rf_stats = run.reaching_field(receptacle_mesh, (), num_samples, seed)
    bodies = run.arm_clear_run(dirs, hor, seed, CANDIDATES_PER_SAMPLE, refine, "neutral", None, profile,
                               keep_stage2=True)
    res = run.result(bodies, profile.name, seed, rf_stats)
    stage2 = bodies.optimisation.stage2_params
    metrics, _ = run.measure(bodies, stage2)
    return res, [(m, smplx_dict(stage2, i, bodies.gender, bodies.body_model)) for i, m in enumerate(metrics)]


def warm_caches(bundle: ModelBundle, spot: Spot) -> float:
    """Build what the service caches by mesh content (the receptacle's ray scene and grid, its exact SDF, the
    prepared object and its grid) before the timed runs, as for meshes a running service has seen; returns ms."""
    from service.core.grasp.object import prepare_object
    from service.core.wholebody.scene_data import exact_scene_sdf, object_grid, object_surface, obstacle_scene

    t = time.perf_counter()
    scene = obstacle_scene(bundle, spot.receptacle)
    _ = scene.distance_field
    exact_scene_sdf(bundle, scene)
    prepare_object(bundle, spot.object)
    object_grid(bundle, spot.object)
    object_surface(bundle, spot.object)
    return 1000.0 * (time.perf_counter() - t)


def run(profiles: Sequence[str] = PROFILES, n_configs: int = 12, samples: int = 2, seed: int = 0, refine: bool = True,
        log: Callable[..., None] = print,
        bundle: ModelBundle | None = None) -> dict:
    """Run every profile on the same spots; returns per-sample records, per-spot figures and the summary."""
    from tqdm import tqdm

    from service.core.bundle import ModelBundle
    from service.core.errors import CoreError, ModelUnavailable
    from service.core.wholebody.pipeline import synthesize_wholebody
    from service.training.eval.flex_like import synthesize_flex_like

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
            staged = prof in DERIVED_ROWS.values()  # the run also gives another row: measure its stage-2 bodies
            try:
                if staged:
                    res, stage2 = staged_run(bundle, spot.object, spot.receptacle, spot.hand, num_samples=samples,
                                             seed=seed + i, profile=_run_profile(prof), refine=refine)
                else:
                    res, stage2 = synthesize_flex_like(bundle, spot.object, spot.receptacle, spot.hand,
                                                       num_samples=samples, seed=seed + i,
                                                       profile=_run_profile(prof), refine=refine), None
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
            for j, s in enumerate(res.samples):
                base = {"spot": spot.name, "hand": spot.hand, "family": spot.family, "time_s": per_sample_s,
                        "cpu_s": cpu_s,
                        "object_height_m": float(spot.object.bounds[:, 2].mean()),
                        "translated_back": s.translated_back, "stepped_out_m": s.stepped_out_m}
                if prof == "paper":  # the published result is the run's stage 2; its time leaves the contact out
                    records.append({**base, "profile": "paper", "time_s": per_sample_s - contact_s,
                                    "cpu_s": cpu_s - contact_s, **stage2[j][0]})
                    records.append({**base, "profile": "paper_contact", **s.metrics})
                    continue
                records.append({**base, "profile": prof, **s.metrics})
                if prof == "fast":  # same run, stage-2 result
                    records.append({**base, "profile": "fast_stages_1_2", **stage2[j][0]})
            side = res.samples[0].mano["side"]
            final = body_diversity_cm(bundle, [s.smplx for s in res.samples], side)
            derived = next((d for d, src in DERIVED_ROWS.items() if src == prof), None)
            staged_div = body_diversity_cm(bundle, [b for _, b in stage2], side) if derived else final
            per_spot.append({"spot": spot.name, "profile": prof,
                             "diversity_cm": staged_div if prof == "paper" else final,
                             "time_s": per_sample_s, "cache_build_ms": cold_ms,
                             "timings_ms": res.timings, "iterations": res.iterations,
                             "reaching_field": res.reaching_field})
            if derived:  # the other row of the same run
                per_spot.append({"spot": spot.name, "profile": derived,
                                 "diversity_cm": final if prof == "paper" else staged_div})
            kept[(i, prof)] = res.samples
            bar.update(1)
    bar.close()
    shown = [p for p in ("fast", "fast_stages_1_2", "paper", "paper_contact", "flex")
             if p in profiles or DERIVED_ROWS.get(p) in profiles]
    summary = summarise(records, per_spot, shown)
    networks = {a["id"]: a["sha256"] for a in bundle.describe() if a["kind"] == "network"}
    doc = {"summary": summary, "plausibility_by_band": plausibility_by_band(records, shown), "spots": per_spot,
           "records": records, "skipped": skipped,
           "networks": networks,
           "settings": {"configs": n_configs, "samples": samples, "seed": seed, "refine": refine, "torch_threads": 1,
                        "cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()),
                        "wall_s": time.perf_counter() - t_run}}
    return {"summary_doc": doc, "summary": summary, "samples": kept, "spots": spot_list, "profiles": profiles}


def summarise(records: list[dict], per_spot: list[dict], profiles: Sequence[str]) -> list[dict]:
    """The table's rows: per profile, the means of the per-sample figures and the median time."""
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
            "grasping_arm_through_pct": 100.0 * float(np.mean([bool(r.get("grasping_arm_through_receptacle"))
                                                               for r in rs])),
            "free_arm_through_pct": 100.0 * float(np.mean([bool(r.get("free_arm_through_receptacle")) for r in rs])),
            "failed_spots": sum(1 for p in per_spot if p["profile"] == src and "error" in p),
            **plausibility_summary(rs),
            "trunk_lean_deg_0.6_1.2": plausibility_summary(
                [r for r in rs if 0.6 <= r["object_height_m"] < 1.2])["trunk_lean_deg"],
        })
    fast = next((r for r in rows if r["profile"] == "fast"), None)
    for r in rows:
        if fast is not None:
            r["time_ratio_vs_fast"] = r["time_s_median"] / fast["time_s_median"]
    return rows


HEIGHT_BANDS_M = ((0.0, 0.4), (0.4, 0.6), (0.6, 1.2), (1.2, 1.6), (1.6, math.inf))
HEAD_INSIDE_SHARE = 0.05  # a head counts as inside the receptacle when more than this share of it is


def plausibility_summary(records: list[dict]) -> dict:
    """Balance, support, trunk lean and head clearance over records (DESIGN §7): balanced %, mean balance margin
    (cm, bodies with a base of support), both legs supported %, mean trunk lean (°), heads inside the receptacle
    (%, more than ``HEAD_INSIDE_SHARE`` of the head), mean centre-of-pressure distance (cm)."""
    if not records:
        return {k: float("nan") for k in ("balanced_pct", "balance_margin_cm", "both_legs_supported_pct",
                                          "trunk_lean_deg", "head_inside_pct", "centre_of_pressure_distance_cm")}

    def mean_of(key: str) -> float:
        vals = [float(r[key]) for r in records if r.get(key) is not None]
        return float(np.mean(vals)) if vals else float("nan")

    return {
        "balanced_pct": 100.0 * float(np.mean([bool(r["balanced"]) for r in records])),
        "balance_margin_cm": mean_of("balance_margin_cm"),
        "both_legs_supported_pct": 100.0 * float(np.mean([r["left_leg_supported"] and r["right_leg_supported"]
                                                           for r in records])),
        "trunk_lean_deg": mean_of("trunk_lean_deg"),
        "head_inside_pct": 100.0 * float(np.mean([r.get("head_in_receptacle_share", 0.0) > HEAD_INSIDE_SHARE
                                                  for r in records])),
        "centre_of_pressure_distance_cm": mean_of("centre_of_pressure_distance_cm"),
    }


def plausibility_by_band(records: list[dict], profiles: Sequence[str]) -> list[dict]:
    """:func:`plausibility_summary` per profile and object-height band (``HEIGHT_BANDS_M``)."""
    rows = []
    for prof in profiles:
        for lo, hi in HEIGHT_BANDS_M:
            rs = [r for r in records if r["profile"] == prof and lo <= r["object_height_m"] < hi]
            if rs:
                rows.append({"profile": prof, "band_m": [lo, None if math.isinf(hi) else hi], "samples": len(rs),
                             **plausibility_summary(rs)})
    return rows


def format_table(results: dict) -> str:
    cols = [("profile", "{}"), ("samples", "{}"), ("body_receptacle_penetration_pct", "{:.2f}"),
            ("hand_object_penetration_pct", "{:.2f}"), ("hand_object_contact_ratio", "{:.3f}"),
            ("body_diversity_cm", "{:.1f}"), ("time_s_median", "{:.2f}"), ("cpu_s_median", "{:.2f}"),
            ("time_ratio_vs_fast", "{:.1f}x"),
            ("hand_match_error_mm", "{:.2f}"), ("abs_lowest_z_cm", "{:.2f}"), ("touching_pct", "{:.0f}"),
            ("grasping_arm_through_pct", "{:.0f}"), ("free_arm_through_pct", "{:.0f}"), ("failed_spots", "{}")]
    heads = ["profile", "samples", "body-rec pen %", "hand-obj pen %", "contact", "body div cm", "time s (median)",
             "CPU s (median)", "vs fast", "hand match mm", "|lowest z| cm", "touching %",
             "grasping arm through %", "free arm through %", "failed spots"]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in results["summary"]:
        lines.append("| " + " | ".join(fmt.format(r.get(k, float("nan"))) for k, fmt in cols) + " |")
    heads = ["profile", "samples", "balanced %", "margin cm", "both legs %", "trunk lean °", "lean ° (0.6–1.2 m)",
             "head inside %", "CoP distance cm"]
    cols = [("profile", "{}"), ("samples", "{}"), ("balanced_pct", "{:.0f}"), ("balance_margin_cm", "{:.1f}"),
            ("both_legs_supported_pct", "{:.0f}"), ("trunk_lean_deg", "{:.1f}"), ("trunk_lean_deg_0.6_1.2", "{:.1f}"),
            ("head_inside_pct", "{:.0f}"), ("centre_of_pressure_distance_cm", "{:.1f}")]
    lines += ["", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in results["summary"]:
        lines.append("| " + " | ".join(fmt.format(r.get(k, float("nan"))) for k, fmt in cols) + " |")
    lines += ["", "| profile | object height m | samples | balanced % | margin cm | both legs % | trunk lean ° | "
                  "head inside % |", "|---|---|---|---|---|---|---|---|"]
    for r in results["summary_doc"].get("plausibility_by_band", []):
        lo, hi = r["band_m"]
        band = f"< {hi:.1f}" if lo == 0 else (f"> {lo:.1f}" if hi is None else f"{lo:.1f}–{hi:.1f}")
        lines.append(f"| {r['profile']} | {band} | {r['samples']} | {r['balanced_pct']:.0f} | "
                     f"{r['balance_margin_cm']:.1f} | {r['both_legs_supported_pct']:.0f} | {r['trunk_lean_deg']:.1f} | "
                     f"{r['head_inside_pct']:.0f} |")
    s = results["summary_doc"]["settings"]
    lines.append(f"({s['configs']} configurations x {s['samples']} samples, seed {s['seed']}, 1 torch thread, "
                 f"{s['cpu_count']} CPUs, load average at the end {s['load_average'][0]:.1f}, "
                 f"wall {s['wall_s'] / 60:.1f} min)")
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
