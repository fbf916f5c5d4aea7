"""Whole-body grasps (CWGrasp): ReachingField → CGrasp guiding hand + CReach body → optimisation → exact metrics.

For each result one reaching direction is drawn from the object's ReachingField. CGrasp proposes
``CANDIDATES_PER_SAMPLE`` guiding hands for that direction (refined, polished against the object and the
receptacle); they are ranked by (touching the object, hand vertices inside the receptacle, palm-direction error)
and the best one guides. CReach then places a body whose grasping wrist is at the guide's wrist with the arm along
the same direction; the guide's finger pose is transplanted onto the body's hand and its wrist turned to the
guide's orientation, and :mod:`service.core.wholebody_opt` refines the body. Metrics are exact (mesh signed
distances), never the optimiser's grid.

The object's bounding-box centre is the network frame's origin inside :func:`service.core.grasping.generate_grasps`,
so the offset the reference drops (research notes §3.8) is kept; the gaze target is that centre too.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh

from service.core import metrics as metrics_mod
from service.core import wholebody_opt as opt_mod
from service.core.bodies.hands import body_to_hand, correspondence
from service.core.errors import CoreError
from service.core.geometry.distance_field import ReceptacleDistanceField
from service.core.geometry.mesh import content_hash
from service.core.geometry.scene import ObstacleScene
from service.core.reaching_field import compute_reaching_field
from service.core.sdf import MeshSDF

Progress = Callable[[str, int, int], None]
CANDIDATES_PER_SAMPLE = 8
OBJECT_GRID_RESOLUTION_M = 0.003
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

    def as_dict(self) -> dict:
        return {"smplx": self.smplx, "mano": self.mano, "approach_direction": self.approach_direction.tolist(),
                "metrics": self.metrics, "timings": self.timings, "objective": self.objective,
                "translated_back": self.translated_back, "guide": self.guide}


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

def obstacle_scene(bundle, receptacle: trimesh.Trimesh, obstacles: Sequence[trimesh.Trimesh] = ()) -> ObstacleScene:
    """The receptacle and obstacles as one cached :class:`ObstacleScene` (rays, grid SDF), keyed by content."""
    meshes = [receptacle, *obstacles]
    key = "wholebody:" + ":".join(content_hash(np.asarray(m.vertices), np.asarray(m.faces)) for m in meshes)
    scene, _ = bundle.scene_cache.get_or_build(key, lambda: ObstacleScene.from_meshes(meshes, key=key))
    return scene


def _derived(bundle, key: str, build):
    return bundle.derived.get_or_build(key, build)[0]


def exact_scene_sdf(bundle, scene: ObstacleScene) -> MeshSDF:
    """Exact signed distance to the obstacle scene, for the reported body–receptacle penetration."""
    return _derived(bundle, f"exact-sdf:{scene.key}", lambda: MeshSDF(scene.mesh.vertices, scene.mesh.faces))


def object_grid(bundle, obj_mesh: trimesh.Trimesh) -> ReceptacleDistanceField:
    """A fine signed-distance grid of the object for the hand-contact stage (differentiable)."""
    key = "object-grid:" + content_hash(np.asarray(obj_mesh.vertices), np.asarray(obj_mesh.faces))
    return _derived(bundle, key, lambda: ReceptacleDistanceField(obj_mesh, resolution=OBJECT_GRID_RESOLUTION_M,
                                                                 band=0.04))


def index_sets(bundle, body_model: str, side: str) -> opt_mod.BodyIndexSets:
    """The optimiser's vertex sets for a body asset and grasping side (from its annotations)."""

    def build():
        body = bundle.bodies.get(body_model)
        hand = bundle.bodies.get(hand_model_id(body_model, side))
        ann = bundle.bodies.annotations(body_model)
        return opt_mod.BodyIndexSets.from_annotations(ann, side, hand.model.lbs_weights.detach().numpy(),
                                                      body.model.v_template.detach().numpy())

    return _derived(bundle, f"wholebody-sets:{body_model}:{side}", build)


def hand_model_id(body_model: str, side: str) -> str:
    """The MANO asset that matches a SMPL-X asset (same provenance)."""
    return f"{body_model.split('-smplx-')[0]}-mano-{side}"


# ------------------------------------------------------------------------------------------------------------------
# Candidate ranking
# ------------------------------------------------------------------------------------------------------------------

def rank_candidates(touching: np.ndarray, inside_receptacle: np.ndarray, direction_error_deg: np.ndarray) -> np.ndarray:
    """Order of candidates, best first: touching the object, then fewest vertices in the receptacle, then the
    smallest palm-direction error."""
    return np.lexsort((np.asarray(direction_error_deg), np.asarray(inside_receptacle),
                       ~np.asarray(touching, dtype=bool)))


def choose_guides(grasps, receptacle_field, n: int, k: int) -> tuple[np.ndarray, list[dict]]:
    """The best of each consecutive group of ``k`` candidates of a GraspSet (n groups) → indices, ranking info."""
    v = torch.as_tensor(grasps.vertices, dtype=torch.float32)
    with torch.no_grad():
        inside = (receptacle_field(v) < -0.001).sum(-1).numpy() if receptacle_field is not None else np.zeros(len(v))
    contact = np.array([m.get("contact_ratio", 0.0) for m in grasps.metrics])
    err = np.asarray(grasps.direction_error_deg)
    chosen, info = [], []
    for i in range(n):
        sl = slice(i * k, (i + 1) * k)
        order = rank_candidates(contact[sl] > 0, inside[sl], err[sl])
        j = i * k + int(order[0])
        chosen.append(j)
        info.append({"candidate": int(order[0]), "candidates": k, "direction_error_deg": float(err[j]),
                     "receptacle_vertices_inside": int(inside[j]), **grasps.metrics[j]})
    return np.asarray(chosen), info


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


def synthesize_wholebody(bundle, object_mesh: trimesh.Trimesh, receptacle_mesh: trimesh.Trimesh, hand: str, *,
                         num_samples: int = 1, seed: int = 0, gender: str = "neutral", betas=None,
                         profile: str = "fast", max_iterations: int | None = None,
                         obstacles: Sequence[trimesh.Trimesh] = (), progress: Progress | None = None,
                         candidates: int = CANDIDATES_PER_SAMPLE, grasp_network: str = "cgrasp",
                         directions: np.ndarray | None = None) -> WholeBodyResult:
    """Whole-body grasps of ``object_mesh`` resting on ``receptacle_mesh`` (world frame, z-up, metres).

    ``progress(stage, iteration, total)`` is called often (it may raise to cancel). ``directions`` [N, 3]
    replaces the ReachingField draw (for evaluation); ``grasp_network`` picks the guiding-hand generator.
    Raises :class:`CoreError` subclasses for bad or unreachable input, ``ModelUnavailable`` without checkpoints.
    """
    from service.core.grasping import generate_grasps
    from service.core.reaching import reaching_bodies

    if hand not in HANDS:
        raise CoreError("hand must be 'right' or 'left'", field="hand", code="invalid_hand")
    if num_samples < 1:
        raise CoreError("num_samples must be at least 1", field="num_samples")
    prof = opt_mod.get_profile(profile).capped(max_iterations)
    report = progress or (lambda stage, i, total: None)
    timings: dict[str, float] = {}
    t_start = time.perf_counter()

    # 1. ReachingField
    report("reaching_field", 0, 1)
    t0 = time.perf_counter()
    scene = obstacle_scene(bundle, receptacle_mesh, obstacles)
    field_ = scene.distance_field
    obj_v = np.asarray(object_mesh.vertices, dtype=np.float64)
    centre = 0.5 * (obj_v.min(0) + obj_v.max(0))
    rf_stats: dict = {}
    if directions is None:
        rf = compute_reaching_field(obj_v, scene, hand)
        idx, _ = rf.sample(num_samples, seed)
        dirs, hor = rf.directions[idx], rf.horizontal_directions[idx]
        rf_stats = {"counts": rf.stats.get("counts", {}), "height_band": rf.stats.get("height_band"),
                    "directions": len(rf.directions)}
    else:
        dirs = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        num_samples = len(dirs)
        hor = dirs * [1.0, 1.0, 0.0]
        hor = hor / np.maximum(np.linalg.norm(hor, axis=1, keepdims=True), 1e-9)
    timings["reaching_field"] = time.perf_counter() - t0
    report("reaching_field", 1, 1)

    # 2. Guiding hands: candidates per direction, the best of each group
    report("grasp", 0, 1)
    t0 = time.perf_counter()
    try:
        grasps = generate_grasps(bundle, object_mesh, np.repeat(dirs, candidates, axis=0), hand, seed=seed,
                                 refine=True, polish=True, network=grasp_network, receptacle_sdf=field_)
    except ValueError as exc:
        raise CoreError(str(exc), field="object") from exc
    chosen, guide_info = choose_guides(grasps, field_, num_samples, candidates)
    guide_mano = [grasps.mano[j] for j in chosen]
    guide_v = np.asarray(grasps.vertices)[chosen]
    timings["grasp"] = time.perf_counter() - t0
    report("grasp", 1, 1)

    # 3. CReach bodies reaching the guides' wrists along the same directions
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

    # 4. Optimisation
    t0 = time.perf_counter()
    body = bundle.bodies.get(body_model)
    sets = index_sets(bundle, body_model, hand)
    inp = opt_mod.OptimisationInput(params=params0, prior_body_pose=params0["body_pose"], guide_vertices=guide_v,
                                    object_centre=np.tile(centre, (num_samples, 1)), horizontal_directions=hor,
                                    side=hand)
    contact = None
    if prof.contact_iterations > 0:
        from service.core.grasping import prepare_object

        gobj, _ = prepare_object(bundle, object_mesh)
        contact = opt_mod.ContactField(object_grid(bundle, object_mesh), gobj.signed_distance)
    res = opt_mod.optimise(body, sets, inp, field_, prof, object_field=contact, progress=report)
    timings["optimisation"] = time.perf_counter() - t0

    # 5. Exact metrics
    report("metrics", 0, num_samples)
    t0 = time.perf_counter()
    samples = _measure(bundle, body, body_model, sets, res, scene, object_mesh, guide_v, centre, hand, report)
    timings["metrics"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    ms = {f"{k}_ms": 1000.0 * v for k, v in timings.items()}
    per_sample = {k: v / num_samples for k, v in ms.items()}
    gender_out = reach.gender
    hand_faces = np.asarray(grasps.faces)
    out = []
    for i in range(num_samples):
        smplx = {k: np.asarray(v[i]).tolist() for k, v in res.params.items()}
        smplx.update(gender=gender_out, body_model=body_model)
        m = samples[i]
        out.append(WholeBodySample(
            smplx=smplx, mano=dict(guide_mano[i]), approach_direction=dirs[i], metrics=m.pop("_metrics"),
            timings=per_sample, objective=float(res.objective[i]), translated_back=bool(res.translated_back[i]),
            body_vertices=m["body_vertices"], body_faces=body.faces, hand_vertices=guide_v[i],
            hand_faces=hand_faces, guide=guide_info[i]))
    return WholeBodyResult(samples=out, profile=prof.name, seed=seed, hand=hand, timings=ms,
                           reaching_field=rf_stats, iterations=res.iterations)


def _measure(bundle, body, body_model: str, sets, res, scene: ObstacleScene, object_mesh, guide_v: np.ndarray,
             centre: np.ndarray, hand: str, report: Progress) -> list[dict]:
    """DESIGN §7 figures of each final body, from exact signed distances."""
    from service.core.grasping import prepare_object

    with torch.no_grad():
        verts = body(**_tensor_params(res.params)).vertices.double().numpy()
    rec_sdf = exact_scene_sdf(bundle, scene)
    gobj, _ = prepare_object(bundle, object_mesh)
    ann = bundle.bodies.annotations(body_model)
    corr = correspondence(ann, hand)
    back, front = sets.gaze
    out = []
    for i, v in enumerate(verts):
        sd_rec = rec_sdf.signed_distance(v, max_distance=0.01)
        hv = v[corr]
        sd_obj = gobj.signed_distance(hv, max_distance=0.02)
        head = v[front] - v[back]
        to_obj = centre - v[back]
        mets = {
            "body_receptacle_penetration_pct": metrics_mod.penetration_percentage(sd_rec),
            "hand_object_penetration_pct": metrics_mod.penetration_percentage(sd_obj),
            "hand_object_contact_ratio": metrics_mod.contact_ratio(sd_obj),
            "hand_object_max_depth_mm": metrics_mod.max_penetration_depth_mm(sd_obj),
            "hand_match_error_mm": float(np.linalg.norm(hv - guide_v[i], axis=1).mean() * 1000.0),
            "lowest_vertex_z_m": float(v[:, 2].min()),
            "gaze_angle_deg": float(metrics_mod.direction_error_deg(to_obj, head)),
            "touching": bool(metrics_mod.contact_ratio(sd_obj) > 0.0),
        }
        out.append({"_metrics": mets, "body_vertices": v})
        report("metrics", i + 1, len(verts))
    return out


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
