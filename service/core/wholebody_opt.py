"""CWGrasp's whole-body optimisation: refine a CReach body until its hand lies on the guiding CGrasp hand, its
feet stand on the floor, it stays out of the receptacle and it looks at the object (research notes §3.2–3.7).

Stage 1 (body pose, global orientation, translation; the transplanted hand poses fixed)::

    1000·penetration + 1·floor + 20·pose prior + 20·hand(factor 10) + 1·gaze + 1·posture

Stage 2 (the grasping arm's shoulder, elbow and wrist, and that hand's fingers)::

    2000·hand(factor 50) + 1·|Δshoulder|² + 0.8·|Δelbow|² + 0.6·|Δwrist|²

Terms, per sample: *penetration* — signed squared distance σ = s·d² of the ~600 annotated simplified body vertices
to the receptacle (the differentiable grid of :mod:`service.core.geometry.distance_field`), Σ|min(σ − 0.005, 0)|/P,
plus the disconnected-parts term (vertices cut off from the body's largest outside component by penetrating ones
are pulled back by Σσ/P); *floor* — |lowest vertex z|; *pose prior* — mean squared difference to CReach's body
pose; *hand* — mean squared vertex error to the guide plus ``factor`` × the same over the wrist/palm vertices;
*gaze* — angle between the head's forward vector and the direction to the object; *posture* — −cos between the
initial and current pelvis-over-ankles vectors.

The reference's bugs are fixed: the posture term is per sample (the reference builds an N×N matrix that couples
samples), the shoulder prior uses all three components (the reference slices one), the stage-2 priors are the
stage-1 result, and the "1 m" translate-back is decided for each sample from its own penetration (the reference
tests sample 0 and moves all). Losses are summed over samples, so each sample's optimisation does not depend on
the others in the batch.

Profiles: ``paper`` — 800 + 700 Adam iterations at lr 0.01 over the full vertex set, as published; ``fast`` (the
default) — lr 0.02, at most 300 + 200 iterations that stop when the objective stops improving, and
:class:`~service.core.bodies.subset.SubsetSmplx` skinning only the vertices the losses read. ``fast`` adds a short
third stage, *hand contact*: the grasping hand's fingers and wrist against the object's signed distance
(penetration penalty, attraction of the near palm-side vertices, a prior to the stage-2 hand), measured to raise
contact and lower hand–object penetration.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from service.core.bodies.joints import LEFT_WRIST, RIGHT_WRIST
from service.core.bodies.models import SMPLX_PARAMS, SmplxBody
from service.core.bodies.subset import SubsetSmplx

Progress = Callable[[str, int, int], None]

PEN_THRESHOLD = 0.005  # on the signed *squared* distance, m² (≈ 7 cm), as the reference
ARM_JOINTS = {"right": (17, 19, 21), "left": (16, 18, 20)}  # shoulder, elbow, wrist
WEIGHTS_STAGE1 = {"penetration": 1000.0, "floor": 1.0, "pose_prior": 20.0, "hand": 20.0, "gaze": 1.0,
                  "posture": 1.0}
HAND_FACTOR_STAGE1 = 10.0
WEIGHTS_STAGE2 = {"hand": 2000.0, "shoulder": 1.0, "elbow": 0.8, "wrist": 0.6}
HAND_FACTOR_STAGE2 = 50.0
REQUERY_EVERY = 10  # contact stage: exact object distances every this many iterations
CONTACT_WEIGHTS = {"penetration": 200.0, "touch": 2.0, "stay": 30.0, "fingers": 1e-3, "arm": 1e-2}
TOUCH_RADIUS_M = 0.005
PEN_ALLOWANCE_M = 0.0006  # the contact stage tolerates this much depth (penetration counts from 1 mm)
CONTACT_ARM_LR = 0.0  # shoulder and elbow move at this fraction of the fingers' and wrist's rate (0: fixed)
HAND_DONE_M = 0.0002  # stage 2 may stop once every sample's hand is this close (RMS) to its guide


@dataclass(frozen=True)
class Profile:
    """How the optimisation is run; the objective is the same for every profile."""

    name: str
    lr: float
    stage1_iterations: int
    stage2_iterations: int
    early_stop: bool = False
    min_iterations: int = 40
    check_every: int = 10
    rel_tol: float = 1e-3  # stop when every sample improved by less than this fraction over check_every steps
    subset: bool = False
    contact_iterations: int = 0
    contact_lr: float = 0.01

    def capped(self, max_iterations: int | None) -> Profile:
        """The profile with each stage capped at ``max_iterations`` (None: unchanged)."""
        if max_iterations is None:
            return self
        m = max(1, int(max_iterations))
        from dataclasses import replace

        return replace(self, stage1_iterations=min(self.stage1_iterations, m),
                       stage2_iterations=min(self.stage2_iterations, m),
                       contact_iterations=min(self.contact_iterations, m), min_iterations=min(self.min_iterations, m))


PROFILES: dict[str, Profile] = {
    "paper": Profile("paper", lr=0.01, stage1_iterations=800, stage2_iterations=700),
    "fast": Profile("fast", lr=0.02, stage1_iterations=300, stage2_iterations=200, early_stop=True, subset=True,
                    contact_iterations=60),
}


def get_profile(name: str) -> Profile:
    from service.core.errors import CoreError

    if name not in PROFILES:
        raise CoreError(f"unknown optimisation profile {name!r}; known: {sorted(PROFILES)}", field="profile",
                        code="unknown_profile")
    return PROFILES[name]


@dataclass
class BodyIndexSets:
    """Vertex indices (into the full SMPL-X mesh) that the losses read."""

    simplified: np.ndarray  # [P] penetration subset
    adjacency: np.ndarray  # [E, 2] edges between positions in ``simplified``
    hand: np.ndarray  # [H] body vertex of MANO vertex i of the grasping side
    emphasis: np.ndarray  # [K] positions in ``hand`` given extra weight (wrist/palm)
    gaze: tuple[int, int]  # (back of head, between the eyes)
    soles: np.ndarray  # foot vertices near the sole, for the floor term of the subset body
    contact: np.ndarray  # positions in ``hand`` attracted to the object in the contact stage

    @classmethod
    def from_annotations(cls, annotations: dict, side: str, mano_weights: np.ndarray,
                         rest_vertices: np.ndarray) -> BodyIndexSets:
        """From the stand-in annotations; ``mano_weights`` [H, 16] (the MANO skinning weights) picks the
        wrist/palm emphasis set — vertices skinned mostly to the wrist, the stand-in's counterpart of the
        reference's 112 ``interesting_vertices_larger``; ``rest_vertices`` finds the soles."""
        s = annotations["smplx"]
        feet = np.asarray(s["feet_vertices"], dtype=np.int64)
        up = rest_vertices[feet, 1]  # canonical frame is y-up
        soles = feet[up < up.min() + 0.01][::4]
        mano = annotations.get("mano", {})
        contact = np.asarray(mano.get("interaction_vertices", []), dtype=np.int64)
        return cls(simplified=np.asarray(s["simplified_vertices"], dtype=np.int64),
                   adjacency=np.asarray(s["simplified_adjacency"], dtype=np.int64),
                   hand=np.asarray(s[f"{side}_hand_vertices"], dtype=np.int64),
                   emphasis=np.flatnonzero(np.argmax(mano_weights, 1) == 0),
                   gaze=(int(s["gaze_vertices"][1]), int(s["gaze_vertices"][0])), soles=soles, contact=contact)


@dataclass
class OptimisationInput:
    """One batch of N samples: initial world SMPL-X parameters and what each must reach."""

    params: dict[str, np.ndarray]  # [N, k] world SMPL-X (axis-angle), the grasping hand's pose already the guide's
    prior_body_pose: np.ndarray  # [N, 63] CReach's body pose
    guide_vertices: np.ndarray  # [N, H, 3] guiding MANO hand in the world
    object_centre: np.ndarray  # [N, 3] gaze target
    horizontal_directions: np.ndarray  # [N, 3] unit floor directions towards the body (translate-back)
    side: str


@dataclass
class OptimisationResult:
    params: dict[str, np.ndarray]
    objective: np.ndarray  # [N] final stage-2 objective per sample
    terms: dict[str, np.ndarray]  # final stage-1 terms per sample (unweighted)
    translated_back: np.ndarray  # [N] bool
    final_loss: np.ndarray  # [N] stage-1 objective + stage-2 hand term of the final bodies
    iterations: dict[str, int] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    params_before_contact: dict[str, np.ndarray] | None = None  # the stage-2 result when a contact stage ran


def _graph(adjacency: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    a = np.concatenate([adjacency, adjacency[:, ::-1]])
    return a[:, 0], a[:, 1]


def _cut_off(bad: np.ndarray, edges: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Outside vertices not in the largest outside component once the ``bad`` (penetrating or too close)
    vertices and their edges are removed from the graph."""
    src, dst = edges
    p = len(bad)
    keep = ~(bad[src] | bad[dst])
    g = coo_matrix((np.ones(int(keep.sum())), (src[keep], dst[keep])), shape=(p, p))
    _, labels = connected_components(g, directed=False)
    out_labels = labels[~bad]
    counts = np.bincount(out_labels)
    if (counts > 0).sum() <= 1:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(~bad)[out_labels != int(np.argmax(counts))]


def penetration_terms(sd: torch.Tensor, edges: tuple[np.ndarray, np.ndarray],
                      threshold: float = PEN_THRESHOLD, cache: dict | None = None) -> torch.Tensor:
    """Receptacle penetration per sample from signed distances sd [N, P] of the simplified vertices (§3.5).

    ``cache`` (a dict kept across iterations) remembers the cut-off vertices per set of bad vertices: the set
    changes rarely from one iteration to the next, the graph search is the costly part."""
    p = sd.shape[1]
    sigma = torch.sign(sd) * sd * sd
    loss = torch.relu(threshold - sigma).sum(1) / p
    inter = (sigma < threshold).detach().cpu().numpy()
    extra = torch.zeros_like(loss)
    for i in np.flatnonzero(loss.detach().cpu().numpy() > 0):
        bad = inter[i]
        if bad.all() or not bad.any():
            continue
        key = (i, np.packbits(bad).tobytes())
        cut = cache.get(key) if cache is not None else None
        if cut is None:
            cut = _cut_off(bad, edges)
            if cache is not None:
                if len(cache) > 4096:
                    cache.clear()
                cache[key] = cut
        if len(cut):
            extra[i] = sigma[i, torch.as_tensor(cut)].sum() / p
    return loss + extra


def hand_match(hand_v: torch.Tensor, guide: torch.Tensor, emphasis: torch.Tensor, factor: float) -> torch.Tensor:
    """Mean squared vertex error per sample plus ``factor`` × the same over the emphasis vertices (§3.6)."""
    d2 = (hand_v - guide) ** 2
    return d2.mean((1, 2)) + factor * d2[:, emphasis].mean((1, 2))


def gaze_angle(v_back: torch.Tensor, v_front: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Angle (rad) between the head's forward vector and the direction from the back of the head to ``target``."""
    u = v_front - v_back
    w = target - v_back
    c = (u * w).sum(-1) / (u.norm(dim=-1) + 1e-4) / (w.norm(dim=-1) + 1e-4)
    return torch.arccos(c.clamp(-1 + 1e-6, 1 - 1e-6))


def posture_vector(joints: torch.Tensor) -> torch.Tensor:
    """unit(pelvis − mean of the ankles) [N, 3]."""
    h = joints[:, 0] - 0.5 * (joints[:, 7] + joints[:, 8])
    return h / (h.norm(dim=-1, keepdim=True) + 1e-8)


class _Poser:
    """Poses the batch with the full smplx model (paper) or the subset skinning (fast); returns named vertex sets."""

    def __init__(self, body: SmplxBody, sets: BodyIndexSets, betas: np.ndarray, expression: np.ndarray,
                 subset: bool) -> None:
        self.body, self.subset = body, subset
        n = len(betas)
        self.betas = torch.as_tensor(betas, dtype=body.dtype)
        self.expression = torch.as_tensor(expression, dtype=body.dtype)
        groups = {"simplified": sets.simplified, "hand": sets.hand, "gaze": np.asarray(sets.gaze),
                  "floor": np.concatenate([sets.soles, sets.simplified])}
        if subset:
            idx, inverse = np.unique(np.concatenate(list(groups.values())), return_inverse=True)
            self.model = SubsetSmplx(body, idx, betas=self.betas, expression=self.expression, batch=n)
            pos, start = {}, 0
            for k, g in groups.items():
                pos[k] = torch.as_tensor(inverse[start:start + len(g)])
                start += len(g)
        else:
            pos = {k: torch.as_tensor(g) for k, g in groups.items()}
            pos["floor"] = None  # every vertex
        self.pos = pos
        self.hand_model = (SubsetSmplx(body, sets.hand, betas=self.betas, expression=self.expression, batch=n)
                           if subset else None)

    def hand(self, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """Only the grasping hand's vertices [N, H, 3] (stage 2 and the contact stage read nothing else)."""
        if self.hand_model is None:
            return self(p)["hand"]
        return self.hand_model(**{k: p[k] for k in p if k not in ("betas", "expression")})[0]

    def __call__(self, p: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if self.subset:
            v, j = self.model(**{k: p[k] for k in p if k not in ("betas", "expression")})
        else:
            out = self.body(**{**p, "betas": self.betas, "expression": self.expression})
            v, j = out.vertices, out.joints[:, :55]
        res = {k: (v if idx is None else v[:, idx]) for k, idx in self.pos.items()}
        res["joints"] = j
        return res


def _stopper(profile: Profile):
    """Returns check(iteration, per-sample loss) -> True when every sample has converged."""
    state = {"last": None}

    def check(it: int, loss: torch.Tensor) -> bool:
        if not profile.early_stop or (it + 1) % profile.check_every:
            return False
        cur = loss.detach().clone()
        last, state["last"] = state["last"], cur
        if last is None or it + 1 < profile.min_iterations:
            return False
        rel = (last - cur) / last.abs().clamp_min(1e-6)
        return bool((rel < profile.rel_tol).all())

    return check


def optimise(body: SmplxBody, sets: BodyIndexSets, inp: OptimisationInput, receptacle_field, profile: Profile, *,
             object_field=None, progress: Progress | None = None) -> OptimisationResult:
    """Run stages 1 and 2 (and the profile's contact stage when ``object_field`` is given) on a batch."""
    timings: dict[str, float] = {}
    iters: dict[str, int] = {}
    dtype = body.dtype
    n = len(inp.prior_body_pose)
    params = {k: torch.as_tensor(np.asarray(v), dtype=dtype).reshape(n, -1).clone() for k, v in inp.params.items()}
    for k, size in SMPLX_PARAMS.items():
        params.setdefault(k, torch.zeros(n, size, dtype=dtype))
    betas = params.pop("betas", torch.zeros(n, 10, dtype=dtype))
    expression = params.pop("expression", torch.zeros(n, 10, dtype=dtype))
    poser = _Poser(body, sets, betas.numpy(), expression.numpy(), profile.subset)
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
    if back.any():
        params["transl"] = params["transl"] + torch.as_tensor(
            np.asarray(inp.horizontal_directions, dtype=np.float64) * back[:, None], dtype=dtype)

    cut_cache: dict = {}

    def stage1_terms(p: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = poser(p)
        return {
            "penetration": penetration_terms(field_fn(out["simplified"]), edges, cache=cut_cache),
            "floor": out["floor"][..., 2].min(1).values.abs(),
            "pose_prior": ((p["body_pose"] - prior) ** 2).mean(1),
            "hand": hand_match(out["hand"], guide, emphasis, HAND_FACTOR_STAGE1),
            "gaze": gaze_angle(out["gaze"][:, 0], out["gaze"][:, 1], target),
            "posture": -(h0 * posture_vector(out["joints"])).sum(1),
        }

    # ---- stage 1
    free1 = ("body_pose", "global_orient", "transl")
    for k in free1:
        params[k].requires_grad_(True)
    opt = torch.optim.Adam([params[k] for k in free1], lr=profile.lr)
    stop = _stopper(profile)
    total = profile.stage1_iterations
    terms: dict[str, torch.Tensor] = {}
    it = 0
    for it in range(total):
        terms = stage1_terms(params)
        loss = sum(WEIGHTS_STAGE1[k] * v for k, v in terms.items())
        opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        opt.step()
        report("optimisation:stage1", it + 1, total)
        if stop(it, loss):
            break
    iters["stage1"] = it + 1
    timings["stage1"] = time.perf_counter() - t0
    stage1_values = {k: v.detach().numpy().astype(np.float64) for k, v in terms.items()}
    for k in free1:
        params[k] = params[k].detach()

    # ---- stage 2: the grasping arm (and its fingers)
    t0 = time.perf_counter()
    sh, el, wr = ARM_JOINTS[side]
    hand_key = f"{side}_hand_pose"
    bp = params["body_pose"].reshape(n, 21, 3)
    old = {j: bp[:, j - 1].clone() for j in (sh, el, wr)}
    arm = {j: bp[:, j - 1].clone().requires_grad_(True) for j in (sh, el, wr)}
    fingers = params[hand_key].clone().requires_grad_(True)
    opt = torch.optim.Adam([*arm.values(), fingers], lr=profile.lr)
    stop = _stopper(profile)
    total = profile.stage2_iterations
    loss = torch.zeros(n)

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
    iters["stage2"] = it + 1
    with torch.no_grad():
        params = {k: v.detach() for k, v in assemble().items()}
        objective = (WEIGHTS_STAGE2["hand"] * hand_match(poser.hand(params), guide, emphasis,
                                                         HAND_FACTOR_STAGE2)).numpy()
    timings["stage2"] = time.perf_counter() - t0

    before_contact = None
    if object_field is not None and profile.contact_iterations > 0:
        before_contact = {k: v.detach().numpy().astype(np.float64) for k, v in params.items()}
        t0 = time.perf_counter()
        params, iters["contact"] = contact_stage(poser, params, sets, object_field, side, profile,
                                                 progress=report, receptacle_field=receptacle_field)
        timings["contact"] = time.perf_counter() - t0

    with torch.no_grad():  # the whole objective at the end, for best-of-K selection
        final = stage1_terms(params)
        final_loss = (sum(WEIGHTS_STAGE1[k] * v for k, v in final.items())
                      + WEIGHTS_STAGE2["hand"] * hand_match(poser(params)["hand"], guide, emphasis,
                                                            HAND_FACTOR_STAGE2)).numpy()
    result = {k: v.detach().numpy().astype(np.float64) for k, v in params.items()}
    result["betas"] = betas.numpy().astype(np.float64)
    result["expression"] = expression.numpy().astype(np.float64)
    return OptimisationResult(params=result, objective=objective.astype(np.float64), terms=stage1_values,
                              final_loss=final_loss.astype(np.float64), params_before_contact=before_contact,
                              translated_back=back, iterations=iters, timings_s=timings)


class ContactField:
    """The object's signed distance for the contact stage: a differentiable grid whose values are corrected to
    exact distances at the points of the last :meth:`refresh` (d(p) ≈ grid(p) + exact(p₀) − grid(p₀)), so contact
    and penetration are judged to well under a millimetre while gradients come from the grid."""

    def __init__(self, grid, exact: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.grid, self.exact = grid, exact
        self.offset: torch.Tensor | None = None

    def refresh(self, points: torch.Tensor) -> None:
        if self.exact is None:
            return
        p = points.detach()
        with torch.no_grad():
            g = self.grid(p)
        e = torch.as_tensor(self.exact(p.reshape(-1, 3).double().numpy()), dtype=p.dtype).reshape(g.shape)
        self.offset = e - g

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        d = self.grid(points)
        return d if self.offset is None or self.offset.shape != d.shape else d + self.offset


def contact_stage(poser: _Poser, params: dict[str, torch.Tensor], sets: BodyIndexSets, object_field, side: str,
                  profile: Profile, *, progress: Progress | None = None,
                  receptacle_field=None) -> tuple[dict[str, torch.Tensor], int]:
    """Settle the grasping hand on the object: its wrist and fingers (and the shoulder and elbow when
    ``CONTACT_ARM_LR`` > 0), against the object's signed distance ``object_field(points [..., 3])`` (differentiable; a
    :class:`ContactField` is refreshed with exact distances every ``REQUERY_EVERY`` steps).

    Loss per sample: ``CONTACT_WEIGHTS['penetration']``·mean over hand vertices of relu(−d − PEN_ALLOWANCE_M)
    (out of the object) plus mean relu(−d_receptacle) when ``receptacle_field`` is given (and out of the
    furniture), ``['touch']``·mean |d| over the palm-side vertices within ``TOUCH_RADIUS_M`` (onto the surface),
    ``['stay']``·mean squared displacement of the hand vertices from the stage-2 hand (move only what must move),
    and small priors to the stage-2 pose. ``touch``/``penetration`` trades contact against penetration; on the
    12 eval spots × 2 samples with the shipped networks, measured against the stage-2 result: touch 6 → contact
    0.059 → 0.103 but penetration 1.30 → 2.00 %; touch 2 (the default) → contact 0.078, penetration 1.32 %;
    touch 1 with penetration 300 → contact 0.056, penetration 0.91 %. Body–receptacle penetration 0.034 → 0.033 %;
    the hand departs ~3 mm (mean vertex) from the guide, which itself penetrates the object."""
    n = params["transl"].shape[0]
    hand_key = f"{side}_hand_pose"
    joints = ARM_JOINTS[side]
    bp = params["body_pose"].reshape(n, 21, 3)
    f0 = params[hand_key].clone()
    a0 = {j: bp[:, j - 1].clone() for j in joints}
    fingers = f0.clone().requires_grad_(True)
    arm = {j: a0[j].clone().requires_grad_(True) for j in joints}
    wrist = joints[2]
    groups = [{"params": [fingers, arm[wrist]], "lr": profile.contact_lr}]
    if CONTACT_ARM_LR > 0:
        groups.append({"params": [arm[j] for j in joints[:2]], "lr": profile.contact_lr * CONTACT_ARM_LR})
    opt = torch.optim.Adam(groups)
    contact = torch.zeros(poser.pos["hand"].shape[0], dtype=torch.bool)
    contact[torch.as_tensor(sets.contact, dtype=torch.long)] = True
    total = profile.contact_iterations

    def assemble() -> dict[str, torch.Tensor]:
        cols = [arm[j + 1] if (j + 1) in arm else bp[:, j] for j in range(21)]
        return {**params, "body_pose": torch.stack(cols, 1).reshape(n, 63), hand_key: fingers}

    refresh = getattr(object_field, "refresh", None)
    near = None
    it = -1
    w = CONTACT_WEIGHTS
    with torch.no_grad():
        v0 = poser.hand(params)
    for it in range(total):
        hand_v = poser.hand(assemble())
        if refresh is not None and it % REQUERY_EVERY == 0:
            refresh(hand_v)
        d = object_field(hand_v)
        if near is None or it % REQUERY_EVERY == 0:
            near = ((d.detach() < TOUCH_RADIUS_M) & contact).to(d.dtype)
        pen = torch.relu(-PEN_ALLOWANCE_M - d).mean(1)
        if receptacle_field is not None:  # the fingers must not go into the receptacle either
            pen = pen + torch.relu(-receptacle_field(hand_v)).mean(1)
        touch = (d.abs() * near).sum(1) / near.sum(1).clamp_min(1)
        stay = ((hand_v - v0) ** 2).sum(-1).mean(1)
        loss = (w["penetration"] * pen + w["touch"] * touch + w["stay"] * stay
                + w["fingers"] * ((fingers - f0) ** 2).mean(1)
                + w["arm"] * sum(((arm[j] - a0[j]) ** 2).mean(1) for j in joints))
        opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        opt.step()
        if progress is not None:
            progress("optimisation:contact", it + 1, total)
    with torch.no_grad():
        out = {k: v.detach() for k, v in assemble().items()}
    return out, it + 1


WRISTS = {"right": RIGHT_WRIST, "left": LEFT_WRIST}
