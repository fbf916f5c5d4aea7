"""Whole-body grasps (CWGrasp): ReachingField → CGrasp guiding hand + CReach body → optimisation → exact metrics.

For each result one reaching direction is drawn from the object's ReachingField. CGrasp proposes
``CANDIDATES_PER_SAMPLE`` guiding hands for that direction (refined, polished against the object and the
receptacle); they are ranked by (touching the object, hand vertices inside the receptacle, hand–object
penetration, palm-direction error) and the best one guides. CReach then places a body whose grasping wrist is
at the guide's wrist with the arm along the same direction; the guide's finger pose is transplanted onto the
body's hand and its wrist turned to the guide's orientation, and :mod:`service.core.wholebody.optimisation` refines the
body. Metrics are exact (mesh signed distances), never the optimiser's grid.

The object's bounding-box centre is the network frame's origin inside
:func:`~service.core.grasp.pipeline.generate_grasps`, so the offset the reference drops (research notes §3.8) is kept;
the gaze target is that centre too.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from service.core import metrics as metrics_mod
from service.core.bodies.hands import body_to_hand, correspondence
from service.core.errors import CoreError
from service.core.geometry.scene import ObstacleScene
from service.core.reaching_field import compute_reaching_field
from service.core.wholebody.guides import CANDIDATES_PER_SAMPLE, candidate_grasps, choose_guides
from service.core.wholebody.optimise import OptimisationInput, optimise
from service.core.wholebody.profiles import Profile, get_profile
from service.core.wholebody.scene_data import (
    SceneData,
    exact_scene_sdf,
    hand_model_id,
    index_sets,
    object_surface,
    scene_data,
)

Progress = Callable[[str, int, int], None]
NEAR_RECEPTACLE_M = 0.03  # metrics: vertices the grid puts farther out than this are not tested exactly
HANDS = ("right", "left")


@dataclass
class WholeBodySample:
    """One whole-body grasp: JSON-able parameters and figures, plus the arrays for rendering."""

    smplx: dict  # world SMPL-X (DESIGN §3) with gender and body_model
    mano: dict  # the guiding MANO hand (world) with side and body_model
    approach_direction: np.ndarray  # [3] object → hand (the ReachingField ray)
    metrics: dict
    timings: dict  # ms per stage; batched stages are shared equally by the batch's samples
    objective: float
    translated_back: bool
    body_vertices: np.ndarray  # [V, 3] world
    body_faces: np.ndarray
    hand_vertices: np.ndarray  # [H, 3] the guiding hand, world
    hand_faces: np.ndarray
    guide: dict = field(default_factory=dict)  # the chosen candidate: index, its grasp metrics, direction error
    metrics_before_contact: dict | None = None  # the same figures after stage 2, when a contact stage ran
    smplx_before_contact: dict | None = None  # ... and the stage-2 parameters (for evals; not in as_dict)

    def as_dict(self) -> dict:
        d = {"smplx": self.smplx, "mano": self.mano, "approach_direction": self.approach_direction.tolist(),
             "metrics": self.metrics, "timings": self.timings, "objective": self.objective,
             "translated_back": self.translated_back, "guide": self.guide}
        if self.metrics_before_contact is not None:
            d["metrics_before_contact"] = self.metrics_before_contact
        return d


@dataclass
class WholeBodyResult:
    samples: list[WholeBodySample]
    profile: str
    seed: int
    hand: str
    timings: dict  # ms per stage for the whole batch
    reaching_field: dict  # stats of the field that was sampled
    iterations: dict  # optimisation iterations per stage (the batch's)

    def as_dict(self) -> dict:
        return {"samples": [s.as_dict() for s in self.samples], "profile": self.profile, "seed": self.seed,
                "hand": self.hand, "timings": self.timings, "reaching_field": self.reaching_field,
                "iterations": self.iterations}


# ------------------------------------------------------------------------------------------------------------------
# Cached per-scene and per-asset data
# ------------------------------------------------------------------------------------------------------------------


# ------------------------------------------------------------------------------------------------------------------
# Candidate ranking
# ------------------------------------------------------------------------------------------------------------------


# ------------------------------------------------------------------------------------------------------------------
# The pipeline
# ------------------------------------------------------------------------------------------------------------------

def _tensor_params(params: dict, dtype=torch.float32) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.asarray(v), dtype=dtype) for k, v in params.items()
            if k not in ("gender", "body_model", "side")}


def initial_bodies(bundle, reach_params: dict, body_model: str, side: str, guide_mano: list[dict]) -> dict:
    """CReach bodies with the guide's finger pose transplanted and the grasping wrist turned to the guide's
    orientation (``body_to_hand``, without its translation: the feet stay where the CReach placement put them)."""
    body = bundle.bodies.get(body_model)
    hand = bundle.bodies.get(hand_model_id(body_model, side))
    ann = bundle.bodies.annotations(body_model)
    hp = {k: np.stack([np.asarray(g[k], dtype=np.float64) for g in guide_mano]) for k in
          ("global_orient", "hand_pose", "transl", "betas")}
    with torch.no_grad():
        out = body_to_hand(body, hand, _tensor_params(reach_params), _tensor_params(hp), ann)
    params = {k: v.double().numpy() for k, v in out.items()}
    params["transl"] = np.asarray(reach_params["transl"], dtype=np.float64).copy()
    return params


def _check(hand: str, num_samples: int) -> None:
    if hand not in HANDS:
        raise CoreError("hand must be 'right' or 'left'", field="hand", code="invalid_hand")
    if num_samples < 1:
        raise CoreError("num_samples must be at least 1", field="num_samples")


def synthesize_wholebody(bundle, object_mesh: trimesh.Trimesh, receptacle_mesh: trimesh.Trimesh, hand: str, *,
                         num_samples: int = 1, seed: int = 0, gender: str = "neutral", betas=None,
                         profile: str | Profile = "fast", max_iterations: int | None = None,
                         obstacles: Sequence[trimesh.Trimesh] = (), progress: Progress | None = None,
                         candidates: int = CANDIDATES_PER_SAMPLE, refine: bool = True,
                         every_candidate: bool = False) -> WholeBodyResult:
    """Whole-body grasps of ``object_mesh`` resting on ``receptacle_mesh`` (world frame, z-up, metres).

    ``progress(stage, iteration, total)`` is called often (it may raise to cancel). Raises :class:`CoreError`
    subclasses for bad or unreachable input (``Unreachable`` from the ReachingField), ``ModelUnavailable``
    without checkpoints. ``every_candidate`` (for evals) optimises a body for each of a sample's ``candidates``
    guiding hands, not only the ranked best: ``num_samples·candidates`` results, grouped by sample, each
    ``guide["chosen"]`` saying whether it is the one the service would return.
    """
    _check(hand, num_samples)
    prof = get_profile(profile).capped(max_iterations)
    report = progress or (lambda stage, i, total: None)
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    cpu_start = time.process_time()

    report("reaching_field", 0, 1)
    t0 = time.perf_counter()
    sc = scene_data(bundle, object_mesh, receptacle_mesh, obstacles)
    rf = compute_reaching_field(np.asarray(object_mesh.vertices, dtype=np.float64), sc.scene, hand)
    idx, _ = rf.sample(num_samples, seed)
    dirs, hor = rf.directions[idx], rf.horizontal_directions[idx]
    rf_stats = {"counts": rf.stats.get("counts", {}), "height_band": rf.stats.get("height_band"),
                "directions": len(rf.directions)}
    timings["reaching_field"] = time.perf_counter() - t0
    report("reaching_field", 1, 1)

    report("grasp", 0, 1)
    t0 = time.perf_counter()
    grasps = candidate_grasps(bundle, object_mesh, np.repeat(dirs, candidates, axis=0), hand, seed, "cgrasp", refine,
                     sc.field)
    chosen, guide_info = choose_guides(grasps, sc.field, num_samples, candidates, every=every_candidate)
    if every_candidate:
        dirs, hor = np.repeat(dirs, candidates, axis=0), np.repeat(hor, candidates, axis=0)
    timings["grasp"] = time.perf_counter() - t0
    report("grasp", 1, 1)
    return _reach_optimise_measure(bundle, sc, object_mesh, hand, dirs, hor, grasps, chosen, guide_info, gender,
                                   betas, prof, seed, report, timings, (t_start, cpu_start), rf_stats)


def random_directions(n: int, rng: np.random.Generator, elevation_deg: tuple[float, float] = (-30.0, 45.0)
                      ) -> np.ndarray:
    """Unit directions with uniform azimuth and elevation in ``elevation_deg`` (FLEX-like initialisation)."""
    az = rng.uniform(0.0, 2 * np.pi, n)
    el = np.radians(rng.uniform(*elevation_deg, n))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)


def synthesize_flex_like(bundle, object_mesh: trimesh.Trimesh, receptacle_mesh: trimesh.Trimesh, hand: str, *,
                         num_samples: int = 1, seed: int = 0, gender: str = "neutral", betas=None,
                         profile: str | Profile = "fast", max_iterations: int | None = None,
                         obstacles: Sequence[trimesh.Trimesh] = (), progress: Progress | None = None,
                         initialisations: int = CANDIDATES_PER_SAMPLE, refine: bool = True) -> WholeBodyResult:
    """The FLEX-like baseline for the sample-efficiency comparison: no ReachingField and no direction control.
    For each result, ``initialisations`` random directions; guiding hands from the non-controllable
    ``cgrasp_baseline``; CReach bodies for the side each hand actually comes from (−palm direction); all are
    optimised and the one with the lowest final objective is kept (FLEX's best-of selection)."""
    _check(hand, num_samples)
    prof = get_profile(profile).capped(max_iterations)
    report = progress or (lambda stage, i, total: None)
    timings: dict[str, float] = {"reaching_field": 0.0}
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    sc = scene_data(bundle, object_mesh, receptacle_mesh, obstacles)
    report("grasp", 0, 1)
    t0 = time.perf_counter()
    m = num_samples * initialisations
    rng = np.random.default_rng(seed)
    grasps = candidate_grasps(bundle, object_mesh, random_directions(m, rng), hand, seed, "cgrasp_baseline", refine,
                     sc.field)
    dirs = -np.asarray(grasps.palm_direction, dtype=np.float64)
    dirs[:, 2] = np.clip(dirs[:, 2], -0.95, 0.95)  # CReach needs a facing direction
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hor = dirs * [1.0, 1.0, 0.0]
    hor /= np.linalg.norm(hor, axis=1, keepdims=True)
    info = [{"candidate": 0, "candidates": 1, "direction_error_deg": float(e), **grasps.metrics[i]}
            for i, e in enumerate(grasps.direction_error_deg)]
    timings["grasp"] = time.perf_counter() - t0
    report("grasp", 1, 1)
    return _reach_optimise_measure(bundle, sc, object_mesh, hand, dirs, hor, grasps, np.arange(m), info, gender,
                                   betas, prof, seed, report, timings, (t_start, cpu_start),
                                   {"initialisations": initialisations},
                                   select=initialisations)


def _reach_optimise_measure(bundle, sc: SceneData, object_mesh, hand: str, dirs: np.ndarray, hor: np.ndarray, grasps,
                            chosen: np.ndarray, guide_info: list[dict], gender: str, betas, prof, seed: int,
                            report: Progress, timings: dict, start: tuple[float, float], rf_stats: dict,
                            select: int = 1) -> WholeBodyResult:
    """CReach bodies for the chosen guides, optimisation, best-of-``select`` selection, exact metrics."""
    from service.core.reach.pipeline import reaching_bodies

    n = len(chosen)
    guide_mano = [grasps.mano[j] for j in chosen]
    guide_v = np.asarray(grasps.vertices)[chosen]

    report("reach", 0, 1)
    t0 = time.perf_counter()
    mano_model = bundle.bodies.get(guide_mano[0]["body_model"])
    with torch.no_grad():
        mp = {k: torch.as_tensor(np.stack([g[k] for g in guide_mano]), dtype=torch.float32)
              for k in ("global_orient", "hand_pose", "transl", "betas")}
        wrists = mano_model(**mp).joints[:, 0].double().numpy()
    reach = reaching_bodies(bundle, wrists, dirs, hand, gender=gender, betas=betas, num_samples=1, seed=seed)
    body_model = reach.body_model
    params0 = initial_bodies(bundle, reach.params, body_model, hand, guide_mano)
    timings["reach"] = time.perf_counter() - t0
    report("reach", 1, 1)

    t0 = time.perf_counter()
    body = bundle.bodies.get(body_model)
    sets = index_sets(bundle, body_model, hand)
    inp = OptimisationInput(params=params0, prior_body_pose=params0["body_pose"], guide_vertices=guide_v,
                                    object_centre=np.tile(sc.centre, (n, 1)), horizontal_directions=hor,
                                    side=hand)
    contact = object_surface(bundle, object_mesh).fresh() if prof.contact_iterations > 0 else None
    res = optimise(body, sets, inp, sc.field, prof, object_field=contact, progress=report)
    keep = np.arange(n)
    if select > 1:
        keep = np.array([g * select + int(np.argmin(res.final_loss[g * select:(g + 1) * select]))
                         for g in range(n // select)])
    timings["optimisation"] = time.perf_counter() - t0
    timings.update({f"optimisation_{stage}": t for stage, t in res.timings_s.items()})

    k = len(keep)
    report("metrics", 0, k)
    t0 = time.perf_counter()
    params = {key: v[keep] for key, v in res.params.items()}
    mets, verts = _measure(bundle, body, body_model, sets, params, sc.scene, object_mesh, guide_v[keep], sc.centre,
                           hand, report)
    timings["metrics"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - start[0]
    timings["cpu_total"] = time.process_time() - start[1]  # CPU seconds of this process (1 torch thread)
    ms = {f"{key}_ms": 1000.0 * v for key, v in timings.items()}
    per_sample = {key: v / k for key, v in ms.items()}
    def smplx_of(p: dict, i: int) -> dict:  # sample i's JSON-able world SMPL-X
        return {key: np.asarray(v[i]).tolist() for key, v in p.items()} | dict(gender=reach.gender,
                                                                              body_model=body_model)

    before, before_smplx = [None] * k, [None] * k
    if res.params_before_contact is not None:  # for comparisons; not part of the timed pipeline
        pb = {key: v[keep] for key, v in {**res.params, **res.params_before_contact}.items()}
        before, _ = _measure(bundle, body, body_model, sets, pb, sc.scene, object_mesh, guide_v[keep], sc.centre,
                             hand, lambda *a: None)
        before_smplx = [smplx_of(pb, i) for i in range(k)]
    hand_faces = np.asarray(grasps.faces)
    out = []
    for i, j in enumerate(keep):
        out.append(WholeBodySample(
            smplx=smplx_of(params, i), mano=dict(guide_mano[j]), approach_direction=dirs[j], metrics=mets[i],
            timings=per_sample, objective=float(res.objective[j]), translated_back=bool(res.translated_back[j]),
            body_vertices=verts[i], body_faces=body.faces, hand_vertices=guide_v[j], hand_faces=hand_faces,
            guide=guide_info[j], metrics_before_contact=before[i], smplx_before_contact=before_smplx[i]))
    return WholeBodyResult(samples=out, profile=prof.name, seed=seed, hand=hand, timings=ms,
                           reaching_field=rf_stats, iterations=res.iterations)


def _measure(bundle, body, body_model: str, sets, params: dict, scene: ObstacleScene, object_mesh,
             guide_v: np.ndarray, centre: np.ndarray, hand: str, report: Progress) -> tuple[list[dict], np.ndarray]:
    """DESIGN §7 figures of each final body, from exact signed distances; also returns the body vertices."""
    from service.core.grasp.pipeline import prepare_object

    with torch.no_grad():
        verts = body(**_tensor_params(params)).vertices.double().numpy()
    rec_sdf = exact_scene_sdf(bundle, scene)
    gobj, _ = prepare_object(bundle, object_mesh)
    corr = correspondence(bundle.bodies.annotations(body_model), hand)
    back, front = sets.gaze
    out = []
    grid = scene.distance_field
    for i, v in enumerate(verts):
        # exact distances where the grid says the surface is near; farther vertices are outside for certain
        sd_rec = np.ones(len(v))
        near = grid.signed_distance(v) < NEAR_RECEPTACLE_M if grid is not None else np.ones(len(v), bool)
        if near.any():
            sd_rec[near] = rec_sdf.signed_distance(v[near], max_distance=0.01)
        hv = v[corr]
        sd_obj = gobj.signed_distance(hv, max_distance=0.02)
        contact = metrics_mod.contact_ratio(sd_obj)
        out.append({
            "body_receptacle_penetration_pct": metrics_mod.penetration_percentage(sd_rec),
            "hand_object_penetration_pct": metrics_mod.penetration_percentage(sd_obj),
            "hand_object_contact_ratio": contact,
            "hand_object_max_depth_mm": metrics_mod.max_penetration_depth_mm(sd_obj),
            "hand_match_error_mm": float(np.linalg.norm(hv - guide_v[i], axis=1).mean() * 1000.0),
            "lowest_vertex_z_m": float(v[:, 2].min()),
            "gaze_angle_deg": float(metrics_mod.direction_error_deg(centre - v[back], v[front] - v[back])),
            "touching": bool(contact > 0.0),
        })
        report("metrics", i + 1, len(verts))
    return out, verts


def scene_meshes(bundle, sample_dict: dict, object_mesh: trimesh.Trimesh,
                 receptacle_mesh: trimesh.Trimesh) -> list[tuple[str, trimesh.Trimesh]]:
    """The parts of one result as world-frame meshes, re-posed from its parameters with the body models:
    body, guiding hand, object, receptacle."""
    sm = sample_dict["smplx"]
    body = bundle.bodies.get(sm["body_model"])
    params = {k: np.asarray(v, dtype=np.float64)[None] for k, v in sm.items() if k not in ("gender", "body_model")}
    with torch.no_grad():
        bv = body(**_tensor_params(params)).vertices[0].double().numpy()
    parts = [("body", trimesh.Trimesh(bv, body.faces, process=False))]
    mano = sample_dict.get("mano")
    if mano:
        hand = bundle.bodies.get(mano["body_model"])
        hp = {k: np.asarray(mano[k], dtype=np.float64)[None] for k in ("global_orient", "hand_pose", "transl",
                                                                        "betas") if k in mano}
        with torch.no_grad():
            hv = hand(**_tensor_params(hp)).vertices[0].double().numpy()
        parts.append(("guide_hand", trimesh.Trimesh(hv, hand.faces, process=False)))
    parts.append(("object", object_mesh))
    parts.append(("receptacle", receptacle_mesh))
    return parts
