"""The whole-body optimisation (research notes §3.2–3.7): refine a batch of CReach bodies until each hand lies on
its guiding CGrasp hand, the feet stand on the floor, the body stays out of the receptacle and looks at the object.

A body deep inside a low receptacle first starts 1 m further out (the translate-back, per sample). Stage 1 moves the
body pose, global orientation and translation (the transplanted hand poses fixed), stage 2 the grasping arm's
shoulder, elbow and wrist and that hand's fingers (terms: :mod:`~service.core.wholebody.objective`); the profile's
contact stage (:mod:`~service.core.wholebody.contact`) then settles the hand on the object. Losses are summed over
samples, so no sample's optimisation depends on the others in the batch (docs/decisions/wholebody-reference-fixes.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from service.core.bodies.joints import ARM_CHAIN
from service.core.bodies.layout import SMPLX_PARAMS
from service.core.bodies.models import SmplxBody
from service.core.geometry.distance_field import ReceptacleDistanceField
from service.core.wholebody.balance import StandingTerms
from service.core.wholebody.compiled_stage1 import run_stage1, stage1_problem
from service.core.wholebody.contact import ContactStage
from service.core.wholebody.hand_fit import hand_fit
from service.core.wholebody.index_sets import BodyIndexSets
from service.core.wholebody.objective import (
    HAND_FACTOR_STAGE2,
    WEIGHTS_STAGE2,
    Stage1Terms,
    _graph,
    hand_match,
    posture_vector,
    stage1_weights,
)
from service.core.wholebody.poser import Poser
from service.core.wholebody.profiles import Profile
from service.core.wholebody.surface import Field

Progress = Callable[[str, int, int], None]

HAND_DONE_M = 0.0002  # stage 2 may stop once every sample's hand is this close (RMS) to its guide
STEP_OUT_INSIDE = 0.05  # a body starting with more of its simplified vertices inside the receptacle steps out
STEP_OUT_M = (0.1, 0.2, 0.3, 0.4, 0.5)  # ... along its horizontal direction, by the least of these that frees it
GAUSS_NEWTON_ITERATIONS = 20  # at most, for the Gauss–Newton stage 2 (it usually stops in a few)


@dataclass
class OptimisationInput:
    """One batch of N samples: initial world SMPL-X parameters and what each must reach."""

    params: dict[str, np.ndarray]  # [N, k] world SMPL-X (axis-angle), the grasping hand's pose already the guide's
    prior_body_pose: np.ndarray  # [N, 63] CReach's body pose
    guide_vertices: np.ndarray  # [N, H, 3] guiding MANO hand in the world
    object_centre: np.ndarray  # [N, 3] gaze target
    horizontal_directions: np.ndarray  # [N, 3] unit floor directions towards the body (translate-back)
    side: str
    receptacle_planes: np.ndarray | None = None  # [F, 4] the receptacle's convex hull (the head stays out of it)


@dataclass
class OptimisationResult:
    params: dict[str, np.ndarray]
    objective: np.ndarray  # [N] final stage-2 objective per sample
    translated_back: np.ndarray  # [N] bool
    final_loss: np.ndarray  # [N] stage-1 objective + stage-2 hand term of the final bodies
    stepped_out_m: np.ndarray  # [N] how far :func:`step_out` moved each body (0: not)
    iterations: dict[str, int] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    stage2_params: dict[str, np.ndarray] | None = None  # the stage-2 bodies, with ``keep_stage2`` (for evals)


# the fields of an OptimisationResult with one row per sample (arrays, or dicts of them; None stays None)
PER_SAMPLE_FIELDS = ("params", "stage2_params", "objective", "translated_back", "final_loss", "stepped_out_m")


def stopper(profile: Profile) -> Callable[[int, torch.Tensor], bool]:
    """Returns check(iteration, per-sample loss) -> True when every sample has converged: its loss moved by less
    than ``rel_tol`` (either way) over the last ``check_every`` steps. A loss that rose is still moving."""
    state = {"last": None}

    def check(it: int, loss: torch.Tensor) -> bool:
        if not profile.early_stop or (it + 1) % profile.check_every:
            return False
        cur = loss.detach().clone()
        last, state["last"] = state["last"], cur
        if last is None or it + 1 < profile.min_iterations:
            return False
        rel = (last - cur) / last.abs().clamp_min(1e-6)
        return bool((rel.abs() < profile.rel_tol).all())

    return check


def adam_stage2(poser: Poser, sets: BodyIndexSets, side: str, params: dict[str, torch.Tensor], guide: torch.Tensor,
                profile: Profile, report: Progress) -> tuple[dict[str, torch.Tensor], int]:
    """Stage 2 as published: Adam on the grasping arm's shoulder, elbow and wrist and that hand's fingers
    → (params, iterations)."""
    n = guide.shape[0]
    emphasis = torch.as_tensor(sets.emphasis)
    _, sh, el, wr = ARM_CHAIN[side]
    hand_key = f"{side}_hand_pose"
    bp = params["body_pose"].reshape(n, 21, 3)
    old = {j: bp[:, j - 1].clone() for j in (sh, el, wr)}
    arm = {j: bp[:, j - 1].clone().requires_grad_(True) for j in (sh, el, wr)}
    fingers = params[hand_key].clone().requires_grad_(True)
    opt = torch.optim.Adam([*arm.values(), fingers], lr=profile.lr)
    stop = stopper(profile)
    total = profile.stage2_iterations

    def assemble() -> dict[str, torch.Tensor]:
        cols = [arm[j + 1] if (j + 1) in arm else bp[:, j] for j in range(21)]
        return {**params, "body_pose": torch.stack(cols, 1).reshape(n, 63), hand_key: fingers}

    it = -1
    for it in range(total):
        hand_v = poser.hand(assemble())
        loss = (WEIGHTS_STAGE2["hand"] * hand_match(hand_v, guide, emphasis, HAND_FACTOR_STAGE2)
                + WEIGHTS_STAGE2["shoulder"] * ((arm[sh] - old[sh]) ** 2).mean(1)
                + WEIGHTS_STAGE2["elbow"] * ((arm[el] - old[el]) ** 2).mean(1)
                + WEIGHTS_STAGE2["wrist"] * ((arm[wr] - old[wr]) ** 2).mean(1))
        opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        opt.step()
        report("optimisation:stage2", it + 1, total)
        if profile.early_stop and it + 1 >= profile.min_iterations and (it + 1) % profile.check_every == 0:
            with torch.no_grad():
                rms = ((hand_v - guide) ** 2).sum(-1).mean(1).sqrt()
            if bool((rms < HAND_DONE_M).all()):
                break
        if stop(it, loss):
            break
    with torch.no_grad():
        return {k: v.detach() for k, v in assemble().items()}, it + 1


def step_out(poser: Poser, field_fn: Field, params: dict[str, torch.Tensor], horizontal: torch.Tensor,
             stuck: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
    """Translations [N, 3] with each ``stuck`` body moved along its horizontal direction (object → body) by the
    least of :data:`STEP_OUT_M` that leaves at most :data:`STEP_OUT_INSIDE` of its simplified vertices inside the
    receptacle, else by the one that leaves fewest (the others stay), and each body's move [N] (m). Stage 1 brings
    the hand back to its guide from there: from deep inside, its local steps often leave the legs in the furniture."""
    transl = params["transl"]
    shares = []
    with torch.no_grad():
        for s in STEP_OUT_M:
            moved = {**params, "transl": transl + s * horizontal}
            shares.append((field_fn(poser(moved)["simplified"]) < 0).double().mean(1).numpy())
    shares = np.stack(shares, 1)  # [N, K]
    ok = shares <= STEP_OUT_INSIDE
    pick = np.where(ok.any(1), ok.argmax(1), shares.argmin(1))
    shift = np.where(stuck, np.asarray(STEP_OUT_M)[pick], 0.0)
    return transl + torch.as_tensor(shift, dtype=transl.dtype)[:, None] * horizontal, shift


def optimise(body: SmplxBody, sets: BodyIndexSets, inp: OptimisationInput, receptacle_field: Field | None,
             profile: Profile, *, object_field: Field | None = None, progress: Progress | None = None,
             keep_stage2: bool = False) -> OptimisationResult:
    """Run stages 1 and 2 (and the profile's contact stage when ``object_field`` is given) on a batch.
    ``keep_stage2`` also returns the stage-2 bodies (evals measure the contact stage's input)."""
    timings: dict[str, float] = {}
    iters: dict[str, int] = {}
    dtype = body.dtype
    n = len(inp.prior_body_pose)
    params = {k: torch.as_tensor(np.asarray(v), dtype=dtype).reshape(n, -1).clone() for k, v in inp.params.items()}
    for k, size in SMPLX_PARAMS.items():
        params.setdefault(k, torch.zeros(n, size, dtype=dtype))
    betas = params.pop("betas", torch.zeros(n, 10, dtype=dtype))
    expression = params.pop("expression", torch.zeros(n, 10, dtype=dtype))
    poser = Poser(body, sets, betas.numpy(), expression.numpy(), profile.subset)
    guide = torch.as_tensor(inp.guide_vertices, dtype=dtype)
    emphasis = torch.as_tensor(sets.emphasis)
    target = torch.as_tensor(inp.object_centre, dtype=dtype).reshape(n, 3)
    prior = torch.as_tensor(inp.prior_body_pose, dtype=dtype)
    edges = _graph(sets.adjacency, len(sets.simplified))
    side = inp.side
    field_fn = receptacle_field if receptacle_field is not None else (lambda x: torch.full(x.shape[:-1], 1.0))

    def report(stage: str, i: int, total: int) -> None:
        if progress is not None and (i % 10 == 0 or i == total):
            progress(stage, i, total)

    # ---- translate-back (per sample): a body deep inside a low receptacle starts 1 m further out
    t0 = time.perf_counter()
    with torch.no_grad():
        out = poser(params)
        h0 = posture_vector(out["joints"])
        inside = (field_fn(out["simplified"]) < 0).double().mean(1).numpy()
    back = (inside > 0.1) & (np.asarray(inp.object_centre).reshape(n, 3)[:, 2] < 0.25)
    horizontal = torch.as_tensor(np.asarray(inp.horizontal_directions, dtype=np.float64).reshape(n, 3), dtype=dtype)
    if back.any():
        params["transl"] = params["transl"] + horizontal * torch.as_tensor(back, dtype=dtype)[:, None]
    stuck = (inside > STEP_OUT_INSIDE) & ~back
    stepped = np.zeros(n)
    if stuck.any():
        params["transl"], stepped = step_out(poser, field_fn, params, horizontal, stuck)

    standing = StandingTerms(sets, target[:, 2], inp.receptacle_planes, dtype) if profile.balance else None
    weights1 = stage1_weights(profile.balance)
    stage1_terms = Stage1Terms(poser, field_fn, edges, prior, guide, emphasis, target, h0, standing,
                               profile.floored)

    # ---- stage 1
    free1 = ("body_pose", "global_orient", "transl")
    stop = stopper(profile)
    total = profile.stage1_iterations
    if profile.compiled and poser.subset and isinstance(receptacle_field, ReceptacleDistanceField | None) \
            and poser.model.shaped.device.type == "cpu":
        problem = stage1_problem(poser.pos, edges, sets.emphasis, guide, target, prior, h0, weights1,
                                 receptacle_field, standing, sets.support_leg, profile.floored)
        params, iters["stage1"] = run_stage1(poser.model, problem, params, profile.lr, total, stop, report)
    else:
        for k in free1:
            params[k].requires_grad_(True)
        opt = torch.optim.Adam([params[k] for k in free1], lr=profile.lr)
        it = 0
        for it in range(total):
            terms = stage1_terms(params)
            loss = sum(weights1[k] * v for k, v in terms.items())
            opt.zero_grad(set_to_none=True)
            loss.sum().backward()
            opt.step()
            report("optimisation:stage1", it + 1, total)
            if stop(it, loss):
                break
        iters["stage1"] = it + 1
        for k in free1:
            params[k] = params[k].detach()
    if profile.floored:  # the lift the losses took off, now in the parameters
        with torch.no_grad():
            params["transl"] = params["transl"].clone()
            params["transl"][:, 2] -= stage1_terms.floored(poser(params))[1]
    timings["stage1"] = time.perf_counter() - t0

    # ---- stage 2: the grasping arm (and its fingers)
    t0 = time.perf_counter()
    if profile.stage2_solver == "gauss_newton":
        params, iters["stage2"] = hand_fit(
            poser.hand_subset(), side, params, guide, sets.emphasis, hand_weight=WEIGHTS_STAGE2["hand"],
            emphasis_factor=HAND_FACTOR_STAGE2, arm_weights=(WEIGHTS_STAGE2["shoulder"], WEIGHTS_STAGE2["elbow"],
                                                             WEIGHTS_STAGE2["wrist"]),
            iterations=min(GAUSS_NEWTON_ITERATIONS, profile.stage2_iterations), done_m=HAND_DONE_M,
            progress=report)
    else:
        params, iters["stage2"] = adam_stage2(poser, sets, side, params, guide, profile, report)
    with torch.no_grad():
        objective = (WEIGHTS_STAGE2["hand"] * hand_match(poser.hand(params), guide, emphasis,
                                                         HAND_FACTOR_STAGE2)).numpy()
    timings["stage2"] = time.perf_counter() - t0

    def as_arrays(p: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
        out = {k: v.detach().numpy().astype(np.float64) for k, v in p.items()}
        out["betas"] = betas.numpy().astype(np.float64)
        out["expression"] = expression.numpy().astype(np.float64)
        return out

    stage2 = as_arrays(params) if keep_stage2 else None
    if object_field is not None and profile.contact_iterations > 0:
        t0 = time.perf_counter()
        stage = ContactStage(poser, sets, side, object_field, receptacle_field=receptacle_field)
        params, iters["contact"] = stage.run(params, profile.contact_iterations, progress=report)
        timings["contact"] = time.perf_counter() - t0

    with torch.no_grad():  # the whole objective at the end, for best-of-K selection
        final = stage1_terms(params)
        final_loss = (sum(weights1[k] * v for k, v in final.items())
                      + WEIGHTS_STAGE2["hand"] * hand_match(poser(params)["hand"], guide, emphasis,
                                                            HAND_FACTOR_STAGE2)).numpy()
    return OptimisationResult(params=as_arrays(params), objective=objective.astype(np.float64),
                              final_loss=final_loss.astype(np.float64), stage2_params=stage2,
                              translated_back=back, iterations=iters, timings_s=timings, stepped_out_m=stepped)

