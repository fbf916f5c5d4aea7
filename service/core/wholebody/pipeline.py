"""Whole-body grasps (CWGrasp): ReachingField → CGrasp guiding hand + CReach body → optimisation → exact metrics.

For each result one reaching direction is drawn from the object's ReachingField. CGrasp proposes
``CANDIDATES_PER_SAMPLE`` guiding hands for that direction and the best-ranked one guides
(:mod:`service.core.wholebody.guides`). CReach then places a body whose grasping wrist is at the guide's wrist with
the arm along the same direction; the guide's finger pose is transplanted onto the body's hand and its wrist turned
to the guide's orientation, and :mod:`service.core.wholebody.optimise` refines the body. A sample whose grasping arm
passes through the receptacle, in the start body or the optimised one, takes another direction of the field
(:meth:`WholeBodyRun.arm_clear_guides`, :meth:`WholeBodyRun.arm_clear_bodies`). Metrics are exact (mesh signed
distances), never the optimiser's grid. The gaze target is the object's bounding-box centre (the network
frame's origin; docs/decisions/wholebody-reference-fixes.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import torch
import trimesh

from service.core import metrics as metrics_mod
from service.core.bodies.hands import body_to_hand, correspondence
from service.core.bodies.models import SmplxBody
from service.core.errors import CoreError
from service.core.geometry.distance_field import ReceptacleDistanceField
from service.core.geometry.scene import ObstacleScene
from service.core.geometry.sdf import MeshSDF
from service.core.plausibility import plausibility, regions_of
from service.core.reach.pipeline import reaching_bodies, redraw_seed
from service.core.reaching_field import ReachingField
from service.core.standing.body_reach import reaching_field_for_body
from service.core.standing.body_size import requested_size
from service.core.wholebody.arm_crossing import GRID_SURE_M, arms_through
from service.core.wholebody.guides import (
    CANDIDATES_PER_SAMPLE,
    Guides,
    candidate_grasps,
    choose_guides,
    replacement_order,
)
from service.core.wholebody.index_sets import BodyIndexSets
from service.core.wholebody.optimise import PER_SAMPLE_FIELDS, OptimisationInput, OptimisationResult, optimise
from service.core.wholebody.profiles import Profile, get_profile
from service.core.wholebody.scene_data import (
    SceneData,
    exact_scene_sdf,
    hand_model_id,
    index_sets,
    object_surface,
    scene_data,
)

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from service.core.bundle import ModelBundle

Progress = Callable[[str, int, int], None]
HANDS = ("right", "left")
SPARE_ROUNDS, SPARES_PER_SAMPLE = 3, 2  # spare directions drawn a round for each sample whose arm crosses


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
    stepped_out_m: float  # how far the body was first moved out of the receptacle (``optimise.step_out``)
    body_vertices: np.ndarray  # [V, 3] world
    body_faces: np.ndarray
    hand_vertices: np.ndarray  # [H, 3] the guiding hand, world
    hand_faces: np.ndarray
    guide: dict = field(default_factory=dict)  # the chosen candidate: index, its grasp metrics, direction error

    def as_dict(self) -> dict:
        return {"smplx": self.smplx, "mano": self.mano, "approach_direction": self.approach_direction.tolist(),
                "metrics": self.metrics, "timings": self.timings, "objective": self.objective,
                "translated_back": self.translated_back, "stepped_out_m": self.stepped_out_m, "guide": self.guide}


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


@dataclass
class StartBodies:
    """CReach's bodies set onto their guides, the optimisation's start, one per guide."""

    params: dict[str, np.ndarray]  # world SMPL-X arrays [N, ...]
    body_model: str
    gender: str
    arm_through: np.ndarray  # [N] bool: the grasping arm's bones pass inside the receptacle

    def replaced(self, rows: np.ndarray, other: StartBodies, src: np.ndarray) -> StartBodies:
        """A copy with bodies ``rows`` taken from ``other``'s ``src``."""
        return StartBodies.concat([self, other]).take(replacement_order(len(self.arm_through), rows, src))

    def take(self, idx: np.ndarray) -> StartBodies:
        """The bodies ``idx``."""
        return replace(self, params={k: v[idx] for k, v in self.params.items()}, arm_through=self.arm_through[idx])

    @staticmethod
    def concat(parts: Sequence[StartBodies]) -> StartBodies:
        """The bodies of ``parts`` (of one body model) in order."""
        return replace(parts[0], params={k: np.concatenate([p.params[k] for p in parts]) for k in parts[0].params},
                       arm_through=np.concatenate([p.arm_through for p in parts]))


@dataclass
class OptimisedBodies:
    """The optimised bodies of a run, one per guide, before they are measured."""

    guides: Guides
    body_model: str
    gender: str
    optimisation: OptimisationResult
    body: SmplxBody  # the SMPL-X model that poses them
    sets: BodyIndexSets

    def take(self, keep: np.ndarray) -> OptimisedBodies:
        """The bodies ``keep`` (with their guides)."""
        res = self.optimisation
        res = replace(res, **{f: _rows(getattr(res, f), keep) for f in PER_SAMPLE_FIELDS})
        return replace(self, guides=self.guides.take(keep), optimisation=res)

    def replaced(self, rows: np.ndarray, other: OptimisedBodies, src: np.ndarray) -> OptimisedBodies:
        """A copy with bodies ``rows`` taken from ``other``'s ``src`` (with their guides)."""
        res, theirs = self.optimisation, other.optimisation
        order = replacement_order(len(res.objective), rows, src)
        res = replace(res, **{f: _rows(_joined(getattr(res, f), getattr(theirs, f)), order)
                              for f in PER_SAMPLE_FIELDS})
        return replace(self, guides=self.guides.replaced(rows, other.guides, src), optimisation=res)


def _rows(value: np.ndarray | dict | None, idx: np.ndarray) -> np.ndarray | dict | None:
    """Rows ``idx`` of a per-sample array, or of each array of a dict (None stays None)."""
    if value is None:
        return None
    return {k: v[idx] for k, v in value.items()} if isinstance(value, dict) else value[idx]


def _joined(mine: np.ndarray | dict | None, theirs: np.ndarray | dict | None) -> np.ndarray | dict | None:
    """Two per-sample arrays (or dicts of them) one after the other (None stays None)."""
    if mine is None:
        return None
    if isinstance(mine, dict):
        return {k: np.concatenate([v, theirs[k]]) for k, v in mine.items()}
    return np.concatenate([mine, theirs])


def check_request(hand: str, num_samples: int) -> None:
    """Raise :class:`CoreError` for a hand other than right/left or fewer than one sample."""
    if hand not in HANDS:
        raise CoreError("hand must be 'right' or 'left'", field="hand", code="invalid_hand")
    if num_samples < 1:
        raise CoreError("num_samples must be at least 1", field="num_samples")


def synthesize_wholebody(bundle: ModelBundle, object_mesh: trimesh.Trimesh, receptacle_mesh: trimesh.Trimesh,
                         hand: str, *, num_samples: int = 1, seed: int = 0, gender: str = "neutral",
                         betas: ArrayLike | None = None,
                         profile: str | Profile = "fast", max_iterations: int | None = None,
                         obstacles: Sequence[trimesh.Trimesh] = (), progress: Progress | None = None,
                         candidates: int = CANDIDATES_PER_SAMPLE, refine: bool = True) -> WholeBodyResult:
    """Whole-body grasps of ``object_mesh`` resting on ``receptacle_mesh`` (world frame, z-up, metres).

    ``progress(stage, iteration, total)`` is called often (it may raise to cancel). Raises :class:`CoreError`
    subclasses for bad or unreachable input (``Unreachable`` from the ReachingField), ``ModelUnavailable``
    without checkpoints.
    """
    check_request(hand, num_samples)
    prof = get_profile(profile).capped(max_iterations)
    run = WholeBodyRun(bundle, object_mesh, hand, progress)
    dirs, hor, rf_stats = run.reaching_field(receptacle_mesh, obstacles, num_samples, seed, gender=gender, betas=betas)
    bodies = run.arm_clear_run(dirs, hor, seed, candidates, refine, gender, betas, prof)
    return run.result(bodies, prof.name, seed, rf_stats)


class WholeBodyRun:
    """One run of the pipeline on an object: its scene, progress callback and per-stage timings, with the stages
    as methods (:func:`synthesize_wholebody` chains them; evals chain variants of them)."""

    def __init__(self, bundle: ModelBundle, object_mesh: trimesh.Trimesh, hand: str,
                 progress: Progress | None = None) -> None:
        self.bundle, self.object_mesh, self.hand = bundle, object_mesh, hand
        self.report: Progress = progress or (lambda stage, i, total: None)
        self.timings: dict[str, float] = {}  # seconds per stage
        self.started = (time.perf_counter(), time.process_time())
        self.scene: SceneData | None = None
        self.field: ReachingField | None = None  # the field the directions were drawn from
        self.untried = np.zeros(0)  # its weights, less the directions drawn or tried as spares already
        self.redraw_stats: dict = {}  # what :meth:`arm_clear_guides` and :meth:`arm_clear_bodies` replaced

    def load_scene(self, receptacle_mesh: trimesh.Trimesh, obstacles: Sequence[trimesh.Trimesh] = ()) -> SceneData:
        """The receptacle and obstacles as the run's (cached) scene."""
        self.scene = scene_data(self.bundle, self.object_mesh, receptacle_mesh, obstacles)
        return self.scene

    def reaching_field(self, receptacle_mesh: trimesh.Trimesh, obstacles: Sequence[trimesh.Trimesh],
                       num_samples: int, seed: int, *, gender: str = "neutral", betas: ArrayLike | None = None,
                       body_reach: bool = True) -> tuple[np.ndarray, np.ndarray, dict]:
        """Load the scene and draw ``num_samples`` reaching directions from the object's ReachingField, with the
        standing places a body of ``gender`` and ``betas`` can use (``body_reach``; else the paper's field): the
        directions [n, 3], their horizontal parts [n, 3] and the field's stats."""
        self.report("reaching_field", 0, 1)
        t0 = time.perf_counter()
        sc = self.load_scene(receptacle_mesh, obstacles)
        size = requested_size(self.bundle, gender, betas) if body_reach else None
        rf = reaching_field_for_body(self.bundle, np.asarray(self.object_mesh.vertices, dtype=np.float64), sc.scene,
                                     self.hand, size)
        idx, _ = rf.sample(num_samples, seed)
        self.field, self.untried = rf, np.asarray(rf.probabilities, dtype=float).copy()
        self.untried[idx] = 0.0  # a spare is a direction no sample has
        dirs, hor = rf.directions[idx], rf.horizontal_directions[idx]
        rf_stats = {"counts": rf.stats.get("counts", {}), "height_band": rf.stats.get("height_band"),
                    "directions": len(rf.directions)}
        rf_stats.update({k: rf.stats[k] for k in ("dropped", "body", "body_reach_fallback") if k in rf.stats})
        self.timings["reaching_field"] = time.perf_counter() - t0
        self.report("reaching_field", 1, 1)
        return dirs, hor, rf_stats

    def ranked_guides(self, dirs: np.ndarray, hor: np.ndarray, seed: int, candidates: int, refine: bool) -> Guides:
        """``candidates`` CGrasp hands per direction, the best-ranked of each as its guide."""
        self.report("grasp", 0, 1)
        t0 = time.perf_counter()
        field_ = self.scene.field
        grasps = candidate_grasps(self.bundle, self.object_mesh, np.repeat(dirs, candidates, axis=0), self.hand, seed,
                                  "cgrasp", refine, field_)
        chosen, info = choose_guides(grasps, field_, len(dirs), candidates)
        self.timings["grasp"] = self.timings.get("grasp", 0.0) + time.perf_counter() - t0
        self.report("grasp", 1, 1)
        return Guides.of(grasps, chosen, dirs, hor, info)

    def start_bodies(self, guides: Guides, gender: str, betas: ArrayLike | None, seed: int) -> StartBodies:
        """CReach bodies for the guides, set onto them (:func:`initial_bodies`): the optimisation's start."""
        bundle, hand = self.bundle, self.hand
        self.report("reach", 0, 1)
        t0 = time.perf_counter()
        mano_model = bundle.bodies.get(guides.mano[0]["body_model"])
        with torch.no_grad():
            mp = {k: torch.as_tensor(np.stack([g[k] for g in guides.mano]), dtype=torch.float32)
                  for k in ("global_orient", "hand_pose", "transl", "betas")}
            wrists = mano_model(**mp).joints[:, 0].double().numpy()
        reach = reaching_bodies(bundle, wrists, guides.directions, hand, gender=gender, betas=betas, num_samples=1,
                                seed=seed)
        params = initial_bodies(bundle, reach.params, reach.body_model, hand, guides.mano)
        start = StartBodies(params=params, body_model=reach.body_model, gender=reach.gender,
                            arm_through=self.arm_through(params, reach.body_model))
        self.timings["reach"] = self.timings.get("reach", 0.0) + time.perf_counter() - t0
        self.report("reach", 1, 1)
        return start

    def arm_through(self, params: dict, body_model: str) -> np.ndarray:
        """[N] bool: the grasping arm's bones of the bodies ``params`` pass inside the receptacle
        (:func:`~service.core.wholebody.arm_crossing.arms_through`)."""
        with torch.no_grad():
            joints = self.bundle.bodies.get(body_model)(**_tensor_params(params)).joints[:, :55].double().numpy()
        grid = self.scene.field  # as the metrics read it (:func:`measure_bodies`)
        return arms_through(joints, self.hand, exact_scene_sdf(self.bundle, self.scene.scene).contains,
                            None if grid is None else grid.signed_distance)

    def arm_clear_run(self, dirs: np.ndarray, hor: np.ndarray, seed: int, candidates: int, refine: bool, gender: str,
                      betas: ArrayLike | None, prof: Profile, *, keep_stage2: bool = False) -> OptimisedBodies:
        """Guides, start bodies and optimised bodies for the directions, with the arm checks before and after the
        optimisation (:meth:`arm_clear_guides`, :meth:`arm_clear_bodies`)."""
        guides, start = self.arm_clear_guides(dirs, hor, seed, candidates, refine, gender, betas)
        bodies = self.reach_and_optimise(guides, gender, betas, prof, seed, keep_stage2=keep_stage2, start=start)
        return self.arm_clear_bodies(bodies, gender, betas, prof, seed, candidates, refine, keep_stage2=keep_stage2)

    def arm_clear_guides(self, dirs: np.ndarray, hor: np.ndarray, seed: int, candidates: int, refine: bool,
                         gender: str, betas: ArrayLike | None) -> tuple[Guides, StartBodies]:
        """The ranked guides for the directions and their start bodies; a sample whose start body's grasping arm
        passes through the receptacle takes instead a spare direction whose start arm does not
        (:meth:`clear_spares`; the optimisation keeps such an arm where it crosses: docs/decisions/arm-crossing.md).
        ``redraw_stats`` counts the samples redrawn and those left crossing."""
        guides = self.ranked_guides(dirs, hor, seed, candidates, refine)
        start = self.start_bodies(guides, gender, betas, seed)
        crossing = np.flatnonzero(start.arm_through)
        spares = self.clear_spares(len(crossing), seed, candidates, refine, gender, betas) if len(crossing) else None
        m = 0 if spares is None else len(spares[0].mano)
        self.redraw_stats = {"arm_through_redrawn": m, "arm_through_kept": len(crossing) - m}
        if m == 0:
            return guides, start
        rows, src = crossing[:m], np.arange(m)
        return guides.replaced(rows, spares[0], src), start.replaced(rows, spares[1], src)

    def clear_spares(self, count: int, seed: int, candidates: int, refine: bool, gender: str,
                     betas: ArrayLike | None) -> tuple[Guides, StartBodies] | None:
        """Guides and start bodies for up to ``count`` field directions not tried yet whose start arm is clear:
        up to ``SPARE_ROUNDS`` rounds of ``SPARES_PER_SAMPLE`` directions for each one still wanted, drawn as the
        field weights them (seeded); None when none was found."""
        found: list[tuple[Guides, StartBodies]] = []
        for attempt in range(1, SPARE_ROUNDS + 1):
            wanted = count - sum(len(g.mano) for g, _ in found)
            k = min(SPARES_PER_SAMPLE * wanted, int((self.untried > 0).sum()))
            if wanted <= 0 or k == 0:
                break
            round_seed = redraw_seed(seed, attempt)
            idx = np.random.default_rng(round_seed).choice(len(self.untried), size=k, replace=False,
                                                           p=self.untried / self.untried.sum())
            self.untried[idx] = 0.0
            spare = self.ranked_guides(self.field.directions[idx], self.field.horizontal_directions[idx], round_seed,
                                       candidates, refine)
            spare_start = self.start_bodies(spare, gender, betas, round_seed)
            clear = np.flatnonzero(~spare_start.arm_through)[:wanted]
            if len(clear):
                found.append((spare.take(clear), spare_start.take(clear)))
        if not found:
            return None
        return Guides.concat([g for g, _ in found]), StartBodies.concat([b for _, b in found])

    def arm_clear_bodies(self, bodies: OptimisedBodies, gender: str, betas: ArrayLike | None, prof: Profile,
                         seed: int, candidates: int, refine: bool, *, keep_stage2: bool = False) -> OptimisedBodies:
        """``bodies`` with each one whose grasping arm went through the receptacle during the optimisation replaced
        by a body optimised from a spare direction (:meth:`clear_spares`) when that one's arm ends clear."""
        rows = np.flatnonzero(self.arm_through(bodies.optimisation.params, bodies.body_model))
        self.redraw_stats.update(arm_through_optimised_again=0, arm_through_freed=0)
        spares = None if not len(rows) else self.clear_spares(len(rows), redraw_seed(seed, SPARE_ROUNDS + 1),
                                                               candidates, refine, gender, betas)
        if spares is None:
            return bodies
        spare, spare_start = spares
        again = self.reach_and_optimise(spare, gender, betas, prof, seed, keep_stage2=keep_stage2, start=spare_start)
        freed = np.flatnonzero(~self.arm_through(again.optimisation.params, again.body_model))
        self.redraw_stats.update(arm_through_optimised_again=len(spare.mano), arm_through_freed=len(freed))
        return bodies.replaced(rows[freed], again, freed)

    def reach_and_optimise(self, guides: Guides, gender: str, betas: ArrayLike | None, prof: Profile, seed: int, *,
                           keep_stage2: bool = False, start: StartBodies | None = None) -> OptimisedBodies:
        """The guides' bodies (``start``, else CReach's: :meth:`start_bodies`) optimised (``keep_stage2``: see
        :func:`optimise`)."""
        bundle, hand, sc, report = self.bundle, self.hand, self.scene, self.report
        n = len(guides.mano)
        start = start or self.start_bodies(guides, gender, betas, seed)
        body_model, params0 = start.body_model, start.params

        t0 = time.perf_counter()
        body = bundle.bodies.get(body_model)
        sets = index_sets(bundle, body_model, hand)
        inp = OptimisationInput(params=params0, prior_body_pose=params0["body_pose"], guide_vertices=guides.vertices,
                                object_centre=np.tile(sc.centre, (n, 1)), horizontal_directions=guides.horizontal,
                                side=hand, receptacle_planes=sc.receptacle_planes)
        contact = object_surface(bundle, self.object_mesh).fresh() if prof.contact_iterations > 0 else None
        res = optimise(body, sets, inp, sc.field, prof, object_field=contact, progress=report, keep_stage2=keep_stage2)
        self.timings["optimisation"] = self.timings.get("optimisation", 0.0) + time.perf_counter() - t0
        for stage, t in res.timings_s.items():
            self.timings[f"optimisation_{stage}"] = self.timings.get(f"optimisation_{stage}", 0.0) + t
        return OptimisedBodies(guides=guides, body_model=body_model, gender=start.gender, optimisation=res, body=body,
                               sets=sets)

    def measure(self, bodies: OptimisedBodies, params: dict, report: Progress | None = None
                ) -> tuple[list[dict], np.ndarray]:
        """DESIGN §7 figures of the bodies ``params`` (world SMPL-X arrays, one per guide of ``bodies``)."""
        return measure_bodies(self.bundle, bodies.body, bodies.body_model, bodies.sets, params, self.scene.scene,
                              self.object_mesh, bodies.guides.vertices, self.scene.centre, self.hand,
                              report or (lambda *a: None), self.scene.receptacle_hull, grid=self.scene.field)

    def result(self, bodies: OptimisedBodies, profile: str, seed: int, rf_stats: dict) -> WholeBodyResult:
        """Measure the bodies and close the run's timings: the result (its ``reaching_field``: ``rf_stats`` and what
        the arm checks replaced)."""
        res, guides = bodies.optimisation, bodies.guides
        k = len(guides.mano)
        self.report("metrics", 0, k)
        t0 = time.perf_counter()
        params = res.params
        mets, verts = self.measure(bodies, params, self.report)
        timings = self.timings
        timings["metrics"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - self.started[0]
        timings["cpu_total"] = time.process_time() - self.started[1]  # CPU seconds of this process (1 torch thread)
        ms = {f"{key}_ms": 1000.0 * v for key, v in timings.items()}
        per_sample = {key: v / k for key, v in ms.items()}
        out = []
        for i in range(k):
            out.append(WholeBodySample(
                smplx=smplx_dict(params, i, bodies.gender, bodies.body_model), mano=dict(guides.mano[i]),
                approach_direction=guides.directions[i], metrics=mets[i], timings=per_sample,
                objective=float(res.objective[i]), translated_back=bool(res.translated_back[i]),
                stepped_out_m=float(res.stepped_out_m[i]),
                body_vertices=verts[i], body_faces=bodies.body.faces, hand_vertices=guides.vertices[i],
                hand_faces=guides.faces, guide=guides.info[i]))
        return WholeBodyResult(samples=out, profile=profile, seed=seed, hand=self.hand, timings=ms,
                               reaching_field=rf_stats | self.redraw_stats, iterations=res.iterations)


def smplx_dict(params: dict, i: int, gender: str, body_model: str) -> dict:
    """Sample ``i`` of batched SMPL-X arrays as JSON-able world SMPL-X parameters (DESIGN §3)."""
    return {key: np.asarray(v[i]).tolist() for key, v in params.items()} | dict(gender=gender, body_model=body_model)


def _tensor_params(params: dict, dtype=torch.float32) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.asarray(v), dtype=dtype) for k, v in params.items()
            if k not in ("gender", "body_model", "side")}


def initial_bodies(bundle: ModelBundle, reach_params: dict, body_model: str, side: str, guide_mano: list[dict]) -> dict:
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


def receptacle_signed_distance(points: np.ndarray, rec_sdf: MeshSDF,
                               grid: ReceptacleDistanceField | None) -> np.ndarray:
    """Signed distances [P] of points [P, 3] to the receptacle as the penetration figure reads them (≤ −1 mm
    counts): the exact inside test (and, inside, the exact distance, capped at 1 cm) where ``grid`` puts a point within
    ``GRID_SURE_M`` (or 1.5 cells of a coarser grid) of the surface; elsewhere the grid's value, whose sign is
    certain there, as :func:`~service.core.wholebody.arm_crossing.arms_through` takes it. Without a grid every point
    is exact."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if grid is None:
        return rec_sdf.signed_distance(p, max_distance=0.01)
    sd = np.asarray(grid.signed_distance(p), dtype=np.float64).reshape(-1)
    band = np.flatnonzero(np.abs(sd) <= max(GRID_SURE_M, 1.5 * grid.resolution))
    sd[band] = 0.01  # outside, unless the exact test says inside
    if len(band):
        inside = band[rec_sdf.contains(p[band])]
        if len(inside):
            sd[inside] = -rec_sdf.unsigned_distance(p[inside], max_distance=0.01)
    return sd


def measure_bodies(bundle: ModelBundle, body: SmplxBody, body_model: str, sets: BodyIndexSets, params: dict,
                   scene: ObstacleScene, object_mesh: trimesh.Trimesh, guide_v: np.ndarray, centre: np.ndarray,
                   hand: str, report: Progress, receptacle_hull: np.ndarray | None = None,
                   grid: ReceptacleDistanceField | None = None) -> tuple[list[dict], np.ndarray]:
    """DESIGN §7 figures of each body, from exact signed distances, with its plausibility (balance, support, trunk
    lean, head clearance: :func:`~service.core.plausibility.plausibility`) and whether each arm passes through
    the receptacle (:func:`~service.core.wholebody.arm_crossing.arms_through`); also returns the body vertices.
    ``grid`` (the scene's by default) decides the receptacle's sign away from its surface
    (:func:`receptacle_signed_distance`)."""
    from service.core.grasp.object import prepare_object

    with torch.no_grad():
        posed = body(**_tensor_params(params))
    verts, joints = posed.vertices.double().numpy(), posed.joints[:, :55].double().numpy()
    regions = regions_of(body)
    rec_sdf = exact_scene_sdf(bundle, scene)
    gobj, _ = prepare_object(bundle, object_mesh)
    corr = correspondence(bundle.bodies.annotations(body_model), hand)
    back, front = sets.gaze
    out = []
    grid = scene.distance_field if grid is None else grid
    near_grid = None if grid is None else grid.signed_distance
    through = {side: arms_through(joints, side, rec_sdf.contains, near_grid) for side in ("right", "left")}
    for i, v in enumerate(verts):
        sd_rec = receptacle_signed_distance(v, rec_sdf, grid)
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
            "grasping_arm_through_receptacle": bool(through[hand][i]),
            "free_arm_through_receptacle": bool(through["left" if hand == "right" else "right"][i]),
            **plausibility(v, body.faces, joints[i], regions, receptacle_hull),
        })
        report("metrics", i + 1, len(verts))
    return out, verts


def scene_meshes(bundle: ModelBundle, sample_dict: dict, object_mesh: trimesh.Trimesh,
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
