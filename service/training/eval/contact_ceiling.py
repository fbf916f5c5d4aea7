"""``grasp-service eval contact-ceiling``: how much hand–object contact the fast pipeline reaches when its guide is
picked in hindsight — a body optimised from every CGrasp candidate, not only the ranked best."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
import trimesh

from service.core.wholebody.guides import (
    CANDIDATES_PER_SAMPLE,
    Guides,
    best_of_groups,
    candidate_grasps,
    guide_info,
    vertices_in_receptacle,
)
from service.core.wholebody.pipeline import Progress, WholeBodyResult, WholeBodyRun, check_request
from service.core.wholebody.profiles import Profile, get_profile
from service.training.eval.wholebody import CONTACT_THRESHOLDS_MM, PENETRATION_LIMIT_PCT, spots, warm_caches

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle


def every_candidate_wholebody(bundle: ModelBundle, object_mesh: trimesh.Trimesh, receptacle_mesh: trimesh.Trimesh,
                              hand: str, *, num_samples: int = 1, seed: int = 0, profile: str | Profile = "fast",
                              max_iterations: int | None = None, obstacles: Sequence[trimesh.Trimesh] = (),
                              progress: Progress | None = None, candidates: int = CANDIDATES_PER_SAMPLE,
                              refine: bool = True) -> WholeBodyResult:
    """:func:`~service.core.wholebody.pipeline.synthesize_wholebody`'s run with a body optimised for each of a
    sample's ``candidates`` guiding hands, not only the ranked best: ``num_samples·candidates`` results, grouped by
    sample, each ``guide["chosen"]`` saying whether it is the one the service would return."""
    check_request(hand, num_samples)
    prof = get_profile(profile).capped(max_iterations)
    run = WholeBodyRun(bundle, object_mesh, hand, progress)
    dirs, hor, rf_stats = run.reaching_field(receptacle_mesh, obstacles, num_samples, seed)
    run.report("grasp", 0, 1)
    t0 = time.perf_counter()
    field_ = run.scene.field
    grasps = candidate_grasps(bundle, object_mesh, np.repeat(dirs, candidates, axis=0), hand, seed, "cgrasp", refine,
                              field_)
    inside = vertices_in_receptacle(grasps, field_)
    best = set(best_of_groups(grasps, inside, num_samples, candidates).tolist())
    every = np.arange(num_samples * candidates)
    info = [{**guide_info(grasps, inside, j, candidates), "chosen": int(j) in best} for j in every]
    dirs, hor = np.repeat(dirs, candidates, axis=0), np.repeat(hor, candidates, axis=0)
    run.timings["grasp"] = time.perf_counter() - t0
    run.report("grasp", 1, 1)
    bodies = run.reach_and_optimise(Guides.of(grasps, every, dirs, hor, info), "neutral", None, prof, seed)
    return run.result(bodies, prof.name, seed, rf_stats)


def contact_ceiling(n_configs: int = 6, samples: int = 2, seed: int = 0, bundle: ModelBundle | None = None) -> dict:
    """How much hand–object contact the fast pipeline reaches when its guide is picked in hindsight: on the spots
    and seeds of :func:`service.training.eval.wholebody.run`, a body is optimised from *every* CGrasp candidate of each
    sample; per sample the chosen candidate's figures and the best contact of any candidate with both penetrations
    within the limit (an oracle, picking by the exact final metric); and the chosen results' contact ratio at several
    thresholds."""
    from scipy.stats import spearmanr
    from tqdm import tqdm

    from service.core.bodies.hands import correspondence
    from service.core.bundle import ModelBundle
    from service.core.grasp.hand import hand_spec
    from service.core.grasp.object import prepare_object

    torch.set_num_threads(1)
    bundle = bundle or ModelBundle.load(torch_threads=1)
    rows, chosen_sd = [], []
    t0 = time.perf_counter()
    for i, spot in enumerate(tqdm(spots(n_configs, seed), unit="spot", desc="contact ceiling")):
        warm_caches(bundle, spot)
        res = every_candidate_wholebody(bundle, spot.object, spot.receptacle, spot.hand, num_samples=samples,
                                        seed=seed + i)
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
