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
:class:`~service.core.bodies.subset.SubsetSmplx` skinning only the vertices the losses read; its stage 1 holds the
body on the floor (``floored``: every vertex set moved down by its lowest floor vertex's height, differentiably, as
FLEX floors its bodies), where the published |lowest z| at weight 1 against the hand's 20 let a body rise to a guide
it could not reach standing (3 of 48 samples of ``eval wholebody``, seeds 0 and 1 with 6 configurations and seed 2
with 12, rose 7.3–12.6 cm; floored, every |lowest z| is within 0.6 cm, at the same metrics and time). ``fast`` adds
a short third stage, *hand contact* (:func:`contact_stage`): Levenberg–Marquardt over the grasping hand's fingers,
wrist, elbow and shoulder against the object's exact near-surface signed distance (:class:`ObjectSurface`) —
penetration pushed out, near palm-side vertices pulled onto the surface, a prior to the stage-2 pose — and then a
discrete *snap* (:func:`snap_hand`): palm shifts and per-joint finger scalings, each kept where it scores best on
the metrics' own distances.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from service.core.bodies.joints import ARM_CHAIN, LEFT_WRIST, RIGHT_WRIST
from service.core.bodies.kinematics import subtrees
from service.core.bodies.layout import SMPLX_PARAMS, full_pose
from service.core.bodies.models import SmplxBody
from service.core.bodies.subset import SubsetSmplx
from service.core.geometry.triangles import closest_offsets, region_constants
from service.core.grasp.snap import vertex_scores
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle

Progress = Callable[[str, int, int], None]

PEN_THRESHOLD = 0.005  # on the signed *squared* distance, m² (≈ 7 cm), as the reference
WEIGHTS_STAGE1 = {"penetration": 1000.0, "floor": 1.0, "pose_prior": 20.0, "hand": 20.0, "gaze": 1.0,
                  "posture": 1.0}
HAND_FACTOR_STAGE1 = 10.0
WEIGHTS_STAGE2 = {"hand": 2000.0, "shoulder": 1.0, "elbow": 0.8, "wrist": 0.6}
HAND_FACTOR_STAGE2 = 50.0
CONTACT_DTYPE = torch.float32  # the contact stage solves in this precision
HAND_DONE_M = 0.0002  # stage 2 may stop once every sample's hand is this close (RMS) to its guide


@dataclass(frozen=True)
class Profile:
    """How the optimisation is run; the objective is the same for every profile, but ``floored`` makes its floor
    term a constraint."""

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
    floored: bool = False  # stage 1 holds the lowest vertex on z = 0 instead of weighing |lowest z| by 1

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
                    contact_iterations=24, floored=True),
}


def get_profile(name: str | Profile) -> Profile:
    """The named profile (a :class:`Profile` passes through: evals run variants of the named ones)."""
    from service.core.errors import CoreError

    if isinstance(name, Profile):
        return name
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
    finger: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # [H] finger of each, −1 palm
    palm_pair: tuple[int, int] | None = None  # positions in ``hand``: unit(v[b] − v[a]) points out of the palm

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
                   gaze=(int(s["gaze_vertices"][1]), int(s["gaze_vertices"][0])), soles=soles, contact=contact,
                   finger=finger_labels(mano_weights))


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

    def floored(out: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Every vertex set moved down by the lowest floor vertex's height [N] (differentiably), and that height."""
        lift = out["floor"][..., 2].min(1).values
        drop = torch.zeros(n, 1, 3, dtype=lift.dtype)
        drop[:, 0, 2] = lift
        return {k: v - drop for k, v in out.items()}, lift

    def stage1_terms(p: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = poser(p)
        if profile.floored:
            out, _ = floored(out)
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
    stage1_values = {k: v.detach().numpy().astype(np.float64) for k, v in terms.items()}
    for k in free1:
        params[k] = params[k].detach()
    if profile.floored:  # the lift the losses took off, now in the parameters
        with torch.no_grad():
            params["transl"] = params["transl"].clone()
            params["transl"][:, 2] -= floored(poser(params))[1]
    timings["stage1"] = time.perf_counter() - t0

    # ---- stage 2: the grasping arm (and its fingers)
    t0 = time.perf_counter()
    _, sh, el, wr = ARM_CHAIN[side]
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


class ObjectSurface:
    """Exact signed distance to the object near its surface, differentiable, for the contact stage.

    Each query point keeps ``keep`` candidate triangles: where it was last looked up, the truly nearest of the ``k``
    triangles with the nearest centroids; a point that has moved more than ``requery_m`` since is looked up again
    at the next call.
    Each call finds the nearest point c on the candidates and returns s·|p − c|, s the sign of (p − c)·n of the
    nearest triangle (of the ones sharing that nearest point, the one facing p most squarely), for a consistently
    oriented closed mesh. The gradient is the unit vector from c to p (the nearest point's own motion does not
    change the distance to first order), so thin walls, rims and stems — where a grid of a few millimetres blurs
    both sides together — are as exact as flat faces. Points farther than ``near_m`` from every candidate use
    ``grid`` (values that far out only steer attraction); without a grid they read ``near_m``."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, grid=None, *, k: int = 16, keep: int = 4,
                 near_m: float = 0.006, requery_m: float = 0.0005,
                 reference: Callable[[np.ndarray], np.ndarray] | None = None,
                 metric: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        from scipy.spatial import cKDTree

        mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64),
                               process=False)
        tris = np.array(mesh.triangles, dtype=np.float64)  # a copy: trimesh's cached arrays are read-only
        self._tree = cKDTree(tris.mean(1))
        # a centroid is at most the longest centroid-to-corner distance from any point of its triangle
        self._reach = float(np.linalg.norm(tris - tris.mean(1, keepdims=True), axis=-1).max())
        self._tri_constants = region_constants(torch.as_tensor(tris, dtype=torch.float32))  # [12, T]
        self._normals = torch.as_tensor(np.array(mesh.face_normals), dtype=torch.float32)
        self.grid, self.k, self.near_m, self.requery_m = grid, min(int(k), len(tris)), float(near_m), float(requery_m)
        self.keep = min(int(keep), self.k)
        self.reference = reference
        self.metric = metric  # the metrics' signed distance within a few mm (numpy, m), for :func:`snap_hand`
        self._offset: torch.Tensor | None = None
        self._cand: torch.Tensor | None = None  # [P, k] candidate faces of each (flattened) point
        self._ref: torch.Tensor | None = None  # [P, 3] where each point was looked up
        self._near: torch.Tensor | None = None  # [P] bool: within reach of the surface there
        self._tol2: torch.Tensor | None = None  # [P] squared distance a point may move before it is looked up again
        self.lookups = 0  # points looked up so far (for tests and figures)

    def fresh(self) -> ObjectSurface:
        """A copy that shares the geometry and has no lookups yet (one per optimisation run: a cached surface is
        never queried itself, so concurrent runs do not share state)."""
        out = copy.copy(self)
        out._cand = out._ref = out._near = out._tol2 = out._offset = None
        out.lookups = 0
        return out

    def _lookup(self, q: torch.Tensor, rows: torch.Tensor | None) -> None:
        pts = q if rows is None else q[rows]
        p64 = pts.double().numpy()
        d0, i0 = self._tree.query(p64, k=1)
        d0 = torch.as_tensor(np.asarray(d0, dtype=np.float32).reshape(len(pts)))
        slack = d0 - (self.near_m + self._reach)
        near = slack <= 0
        idx = torch.as_tensor(np.asarray(i0, dtype=np.int64).reshape(len(pts), 1)).repeat(1, self.k)
        sel = torch.nonzero(near).reshape(-1)
        if len(sel):
            _, ik = self._tree.query(p64[sel.numpy()], k=self.k)
            idx[sel] = torch.as_tensor(np.asarray(ik, dtype=np.int64).reshape(len(sel), self.k))
        if self.keep < self.k and len(sel):  # of the near points' candidates, keep the ones truly nearest now
            with torch.no_grad():
                order = (self._offsets_to(pts[sel], idx[sel]) ** 2).sum(-1).argsort(1)[:, :self.keep]
            idx[sel, :self.keep] = torch.gather(idx[sel], 1, order)
        idx = idx[:, :self.keep].contiguous()
        # a far point need not be looked up until it may have come within reach
        tol2 = torch.clamp_min(0.5 * slack, self.requery_m) ** 2
        self.lookups += len(pts)
        if rows is None:
            self._cand, self._ref, self._near, self._tol2 = idx, pts.clone(), near, tol2
        else:
            self._cand[rows], self._ref[rows], self._near[rows], self._tol2[rows] = idx, pts, near, tol2

    def calibrate(self, points: torch.Tensor) -> None:
        """Make later calls agree with ``reference`` (the distances results are measured with) at these points:
        each point's difference, reference − exact, is added to its value from now on (no-op without one)."""
        if self.reference is None:
            return
        p = points.detach()
        with torch.no_grad():
            self._offset = None
            own = self(p).reshape(-1)
        ref = torch.as_tensor(self.reference(p.reshape(-1, 3).double().numpy()), dtype=own.dtype).reshape(-1)
        self._offset = ref - own

    def look_up(self, points: torch.Tensor) -> None:
        """Look every point up again (calls do it lazily for the points that moved)."""
        self._lookup(points.detach().reshape(-1, 3).float(), None)

    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        shape = points.shape[:-1]
        flat = points.reshape(-1, 3)
        q = flat.detach().float()
        if self._cand is None or self._cand.shape[0] != len(q):
            self._lookup(q, None)
        else:
            moved = torch.nonzero(((q - self._ref) ** 2).sum(-1) > self._tol2).reshape(-1)
            if len(moved):
                self._lookup(q, moved)
        rows = torch.nonzero(self._near).reshape(-1)
        out = (self.grid(flat) if self.grid is not None
               else torch.full((len(q),), self.near_m, dtype=points.dtype))
        if len(rows) == 0:
            return self._offsets(out).reshape(shape)
        qn, cand = q[rows], self._cand[rows]
        with torch.no_grad():
            diff_k = self._offsets_to(qn, cand)  # [M, k, 3]: p − c, c the nearest point of each candidate
            dist_k = diff_k.norm(dim=-1)
            dot_k = (diff_k * self._normals[cand]).sum(-1)
            # the nearest triangle; where several share the nearest point (an edge or a vertex), the one that
            # faces the point most squarely decides the sign (a single face's normal can mislead at a vertex)
            tie = dist_k <= dist_k.min(1, keepdim=True).values + 1e-7
            j = torch.where(tie, dot_k.abs(), torch.full_like(dot_k, -1.0)).argmax(1)
            r = torch.arange(len(qn))
            c, n, dist = qn - diff_k[r, j], self._normals[cand[r, j]], dist_k[r, j]
            sign = torch.where(dot_k[r, j] < 0, -1.0, 1.0)
            # unit direction of growing signed distance: from c to p (outside) or p to c (inside); n on the face
            u = torch.where((dist > 1e-7)[:, None], sign[:, None] * (qn - c) / dist.clamp_min(1e-12)[:, None], n)
            inside_reach = dist <= self.near_m
        d = ((flat[rows] - c.to(points.dtype)) * u.to(points.dtype)).sum(-1)  # = s·|p − c|, gradient u
        keep = rows[inside_reach]
        return self._offsets(out.index_put((keep,), d[inside_reach])).reshape(shape)

    def _offsets_to(self, points: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
        """p − c [M, k, 3] for points [M, 3] and their candidate faces [M, k], c the nearest point on each."""
        p = points[:, None]
        dx, dy, dz, _ = closest_offsets((p[..., 0], p[..., 1], p[..., 2]), self._tri_constants[:, faces].unbind(0))
        return torch.stack([dx, dy, dz], -1)

    def _offsets(self, d: torch.Tensor) -> torch.Tensor:
        if self._offset is None or self._offset.shape != d.shape:
            return d
        return d + self._offset.to(d.dtype)


@dataclass(frozen=True)
class ContactConfig:
    """Residuals, weights and schedule of the contact stage. Residuals are in millimetres (distances) and
    radians (pose changes); the objective is Σ weight·residual² per sample."""

    pen_margin_mm: float = 0.7  # every vertex deeper than this is pushed out (penetration counts from 1 mm)
    pen_soft_mm: float = 0.25  # the push sets in smoothly: s·softplus((−d − margin)/s), so the linear model
    # of each step sees the vertices about to go in
    w_pen: float = 30.0
    attract_target_mm: float = -0.3  # candidates are pulled until they are this deep (contact counts to −1 mm)
    attract_sigma_mm: float = 2.0  # the pull σ·(1 − exp(−gap/σ)) fades for vertices far from the surface
    attract_radius_mm: float = 15.0  # palm-side vertices within this of the surface are candidates
    closing_radius_mm: float = 30.0  # ... this far for a finger that touches nothing yet (it curls until it does)
    w_attract: float = 1.0
    release_at: tuple[int, ...] = ()  # at these iterations (e.g. (3, 12)) a finger still in the object (or the
    # receptacle) is opened: its joint angles scaled by 1 − r, r the least of ``release_steps`` that takes the most
    # out. Off by default: the snap at the end opens stuck fingers and keeps more contact
    release_steps: tuple[float, ...] = (0.05, 0.1, 0.2, 0.35, 0.5)
    w_receptacle: float = 30.0
    w_fingers: float = 300.0  # per squared radian of finger-joint change from the stage-2 pose
    w_wrist: float = 300.0
    w_arm: float = 3000.0  # shoulder and elbow (they move the wrist)
    max_move_mm: float = 2.0  # bound on any vertex's motion per iteration (where the linearisation holds)
    damping: float = 1e-2  # initial Levenberg–Marquardt damping (relative to the normal matrix's diagonal)
    cleanup: int = 3  # last iterations: push out only, hold the vertices already in contact
    cleanup_margin_mm: float = 0.6
    cleanup_pen_factor: float = 30.0  # the push is this much stronger in the clean-up
    cleanup_band_mm: float = 1.0
    snap: HandSnapConfig | None = field(default_factory=lambda: FINAL_SNAP)  # the discrete settle at the end
    coarse: tuple[HandSnapConfig, ...] = field(default_factory=lambda: COARSE_SNAP)  # snaps before ``snap`` (only
    # with it) that also reward vertices a few mm outside: fingers opened by the earlier snap close again
    pre_snap: HandSnapConfig | None = field(default_factory=lambda: PRE_SNAP)  # a snap before the Levenberg–Marquardt
    # steps: opens locked fingers and moves a stuck hand out, so that the steps start from a free hand


@dataclass(frozen=True)
class HandSnapConfig:
    """Candidates and scoring of :func:`snap_hand` (distances in mm). A vertex scores +1 in the metrics' contact
    band (−1, +1], −``w_deep`` at 1 mm or deeper, a further −``w_deeper`` past ``deeper_mm``, and −(1 + ``w_deep``)
    inside the receptacle; a candidate leaving a vertex past ``cap_mm`` loses to every one that does not. With
    ``reward_out_mm`` the +1 reaches that far outside (a coarse round: fingers a few mm off close in)."""

    rounds: int = 2
    scales: tuple[float, ...] = (0.5, 0.65, 0.8, 0.86, 0.91, 0.96, 1.0, 1.04, 1.09, 1.15, 1.25, 1.35, 1.5)
    shifts_mm: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)  # the whole hand along its palm direction
    w_deep: float = 8.0
    deeper_mm: float = 2.5
    w_deeper: float = 12.0
    cap_mm: float = 3.0
    reach_mm: float = 10.0  # a round scores only the vertices this close to the surface at its start
    reward_out_mm: float | None = None  # a vertex scores +1 up to this far outside (None: the band's 1 mm)
    normal_mm: tuple[float, ...] = ()  # also the whole hand along the object's outward normal at its deepest vertices
    prefer_still: bool = True  # on equal scores keep the candidate nearest to no change (else the first: the most
    # open scale, the most negative shift, even for a finger with nothing near)


PRE_SNAP = HandSnapConfig(rounds=1, normal_mm=(1.0, 2.0, 4.0))
COARSE_SNAP = (HandSnapConfig(rounds=1, reward_out_mm=4.0, w_deep=5.5),
               HandSnapConfig(rounds=1, reward_out_mm=2.0, w_deep=5.5))
FINAL_SNAP = HandSnapConfig(w_deep=6.5, normal_mm=(0.5, 1.0))
CONTACT = ContactConfig()


def finger_labels(mano_weights: np.ndarray) -> np.ndarray:
    """Finger of each MANO vertex (0 index, 1 middle, 2 pinky, 3 ring, 4 thumb; −1 palm) from its skinning."""
    j = np.argmax(np.asarray(mano_weights), 1)
    return np.where(j > 0, (j - 1) // 3, -1)


class _HandChain:
    """The grasping hand's vertices as a function of the arm (shoulder, elbow, wrist) and finger rotations, with
    their analytic Jacobian: a rotation δ (axis-angle, in joint k's frame) applied after joint k's own rotation
    turns everything below k about the posed joint J_k by ω = R_k·δ (R_k the joint's world rotation), so a vertex
    moves by ω × (P_k(v) − W_k(v)·J_k), with W_k its skinning weight on k's subtree and P_k that part of its blend.
    For a direction u at the vertex, ∂(u·v)/∂δ = R_kᵀ((P_k − W_k·J_k) × u)."""

    def __init__(self, model: SubsetSmplx, side: str) -> None:
        self.model = model
        parents = model.parents.tolist()
        _, sh, el, wr = ARM_CHAIN[side]
        first = 25 if side == "left" else 40
        self.finger_joints = list(range(first, first + 15))
        self.joints = [sh, el, wr, *self.finger_joints]  # the optimised joints, in parameter order
        w = model.weights  # [H, 55]
        self.used = torch.as_tensor(np.flatnonzero(w.sum(0).detach().numpy() > 0), dtype=torch.long)
        self.w = w[:, self.used]  # [H, U]
        subtree = subtrees(parents)
        mask = torch.tensor([[float(j in subtree[k]) for j in self.used.tolist()] for k in self.joints],
                            dtype=w.dtype)  # [K, U]: joint j below (or at) joint k
        self.sub_w = torch.einsum("hu,ku->hku", self.w, mask)  # [H, K, U]
        self.sub_total = self.sub_w.sum(-1)  # [H, K]

    def pose(self, p: dict[str, torch.Tensor], side: str) -> dict[str, torch.Tensor]:
        m = self.model
        b = m.batch
        dtype = m.shaped.dtype
        rot = axis_angle_to_matrix(full_pose(p, b, dtype))
        g_rot, joints = m.tree.chain(rot, m.rest_joints)
        rest = m.shaped
        if m.has_posedirs:
            feat = (rot[:, 1:] - torch.eye(3, dtype=dtype)).reshape(b, -1)
            rest = rest + (feat @ m.posedirs).reshape(b, -1, 3)
        r_u = g_rot[:, self.used]  # [B, U, 3, 3]
        offs = joints[:, self.used] - (r_u @ m.rest_joints[:, self.used, :, None])[..., 0]
        moved = torch.einsum("buij,bhj->bhui", r_u, rest) + offs[:, None]  # [B, H, U, 3]
        v = torch.einsum("hu,bhui->bhi", self.w, moved)
        transl = p.get("transl")
        t = torch.zeros(b, 1, 3, dtype=dtype) if transl is None else transl.reshape(b, 1, 3)
        jk = joints[:, self.joints]
        part = torch.einsum("hku,bhui->bhki", self.sub_w, moved)  # P_k(v) [B, H, K, 3]
        q = part - self.sub_total[None, :, :, None] * jk[:, None]  # the lever of each vertex about each joint
        return {"vertices": v + t, "q": q, "g_rot": g_rot[:, self.joints]}

    def motion(self, state: dict[str, torch.Tensor], step: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """First-order motion [B, R, 3] (in mm) of the vertices ``rows`` for joint steps [B, K, 3]."""
        q = state["q"][:, rows]
        omega = torch.einsum("bkij,bkj->bki", state["g_rot"], step)
        return 1000.0 * torch.cross(omega[:, None].expand_as(q), q, dim=-1).sum(2)

    def jacobian(self, state: dict[str, torch.Tensor], u: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """∂(u·v)/∂δ [B, R, 3K] of the vertices ``rows`` for directions u [B, R, 3] there."""
        q = state["q"][:, rows]
        c = torch.cross(q, u[:, :, None].expand_as(q), dim=-1)
        jac = torch.einsum("bkji,bhkj->bhki", state["g_rot"], c)  # R_kᵀ c
        return jac.reshape(*jac.shape[:2], -1)


def _continue(aa: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Of the axis-angle vectors of the same rotations as ``aa`` (angle in [0, π]), the ones nearest ``ref``: the
    angle shifted by a multiple of 2π along the same axis, so a parameter does not jump between equivalents."""
    angle = aa.norm(dim=-1, keepdim=True)
    axis = aa / angle.clamp_min(1e-12)
    cands = torch.stack([aa, aa - 2 * np.pi * axis, aa + 2 * np.pi * axis], -2)  # [..., 3, 3]
    best = ((cands - ref[..., None, :]) ** 2).sum(-1).argmin(-1)
    return torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 3)).squeeze(-2)


def contact_stage(poser: _Poser, params: dict[str, torch.Tensor], sets: BodyIndexSets, object_field, side: str,
                  profile: Profile, *, progress: Progress | None = None, receptacle_field=None,
                  config: ContactConfig | None = None, trace: list | None = None
                  ) -> tuple[dict[str, torch.Tensor], int]:
    """Settle the grasping hand on the object by Levenberg–Marquardt over its 15 finger joints, wrist, elbow and
    shoulder (the last two move the wrist), against the object's signed distance ``object_field(points [..., 3])``
    (differentiable in the points, e.g. an :class:`ObjectSurface`; its ``calibrate(points)``, if any, is called
    at the start of the clean-up so the last steps see the distances the metrics use).

    Residuals (``ContactConfig``; mm and rad): every hand vertex deeper than ``pen_margin_mm`` (soft onset) is
    pushed out; palm-side vertices within ``attract_radius_mm`` (``closing_radius_mm`` for a finger touching
    nothing) are pulled to ``attract_target_mm`` inside by σ·(1 − exp(−gap/σ)), which fades for far vertices so
    they do not drag the hand; vertices in the receptacle are pushed out of it; each joint's rotation from its
    stage-2 value (geodesic) is a prior. Each iteration solves the damped Gauss–Newton system with the analytic
    Jacobian of :class:`_HandChain` in a trust region (no vertex moves more than ``max_move_mm``), keeps the step
    only if the cost fell, and adapts the damping to the ratio of actual to predicted decrease. At
    ``release_at`` (off by default) a finger still inside the object or the receptacle is opened
    (``release_steps``), because most of the penetration left after stage 2 is *locked*: a finger over a mug's rim
    or a glass's 2.5–5 mm wall, its vertices inside on both faces, the exact gradients opposite and cancelling, so
    no local step brings them out (a pure push of 40 iterations leaves 1.4 % of the vertices 1–2 mm deep). The
    last ``cleanup`` iterations only push out (30× stronger) and hold what touches. Then ``snap`` (a
    :class:`HandSnapConfig`; None: off) runs :func:`snap_hand`, which opens locked fingers as far as it pays and
    curls the others onto the surface, scored on the metrics' distances. By default three snaps frame the
    steps: ``pre_snap`` (one round, ≥ 1 mm weighing −8, moves out along the object's normal of 1–4 mm) frees
    locked fingers and a stuck hand first, so that the steps start from a free hand; after them the ``coarse``
    rounds (+1 up to 4, then 2 mm outside, −5.5) close the fingers the first snap opened, and ``snap`` (two
    rounds, −6.5, normal moves of 0.5–1 mm) settles them on the ±1 mm band.

    Measured on the 12 results of ``eval wholebody --configs 6 --samples 2`` (the shipped networks, the guides of
    208b5b9), all from the same stage-2 bodies (contact 0.141, penetration 2.01 %): this stage with neither release
    nor snap 0.124 / 1.42 %; with the release (by at most 0.5 at iterations 3 and 12) and no snap 0.066 / 0.58 %;
    release then snap 0.083 / 0.41 %; no release then the snap (the default) 0.110 / 0.59 % (≥ 1 mm weighing −6:
    0.116 / 0.70 %, −7: 0.111 / 0.60 %, −10: 0.100 / 0.50 %); the snap costs ≈0.2 s CPU per sample on top of the 24
    iterations' ≈0.3 s. Tried and not kept (each on about the same contact-per-penetration line, or below it): a
    push-out clean-up after the snap (at −10: 0.089 / 0.52 %), shifts along the object's normal, wrist turns,
    finger spreads, whole-finger scalings, sideways palm shifts, three or more rounds, fewer LM iterations. On the
    12-spot set (other object instances) the release alone gives 0.065 / 0.88 %, the snap 0.094 / 0.72 % (−10:
    0.085 / 0.63 %). With 7cc3ca7's guides (stage 2: 0.152 / 2.60 %) the full eval gives 0.062 / 0.55 % at
    2.19 s per sample for the release, 0.095 / 0.51 % at 2.42 s for the snap. Body–receptacle penetration stays
    0.1 % and every hand touches. Letting the hand in instead (push weight 1, no clean-up, no snap) gives 0.146 /
    3.8 %, and 0.19 at 6.4 %: contact 0.3 is out of reach at penetration ≤ 0.7 % with these guides and this rigid
    hand.

    The three snaps, measured on stage-2 bodies kept from c51363d's ``eval wholebody --configs 6 --samples 2``
    (set A, stage 2: 0.152 / 2.63 %) and, as a check set not tuned on, spots 6–11 of the 12-spot set at seed 1
    (set B, 0.104 / 2.00 %), contact / hand–object penetration: the single snap at −8 A 0.088 / 0.50 %,
    B 0.051 / 0.27 % (at −6: 0.103 / 0.69 %, 0.059 / 0.37 %); equal scores keeping the pose 0.091 / 0.50 %,
    0.054 / 0.28 %; snap, steps, two coarse rounds and the snap (all at −6 after the first) 0.099 / 0.47 %,
    0.067 / 0.33 %; with the first snap's normal moves 0.098 / 0.38 %, 0.068 / 0.31 %; at −4.5 coarse, −5.5 last
    (and those normal moves) 0.114 / 0.59 %, 0.070 / 0.34 %, body–receptacle 0.08 / 0.19 % as before, for
    ≈0.3 s more per sample (five snap rounds, ≈0.45 s, instead of two). In the full pipeline (9fb652c's guides,
    ``--profile fast``) that setting gave 0.106 / 0.50 % at seed 0 but 0.125 / 0.77 % at seed 1 (other yaws;
    the single snap: 0.092 / 0.51 %, 0.088 / 0.54 %), so the default weighs −5.5 coarse, −6.5 last: 0.101 /
    0.43 % and 0.116 / 0.58 % (one coarse round to 3 mm instead: 0.094 / 0.37 %, 0.107 / 0.49 %). Tried and not
    kept (on the same contact-per-penetration line or below it, on sets A and B): the levels distal first, fixed
    angle steps instead of scales, fewer scales or scoring only vertices within 5 mm (≈0.1 s faster, 0.01–0.015
    less contact), 16 or 12 iterations, a weaker push (``w_pen`` 10), more attraction, a weaker finger prior, no
    iterations at all (0.098 / 0.62 %), three rounds in the last snap.
    """
    c = config or CONTACT
    n = params["transl"].shape[0]
    dtype = CONTACT_DTYPE
    out_dtype = params["transl"].dtype
    hand_key = f"{side}_hand_pose"
    model = poser.hand_model or SubsetSmplx(poser.body, sets.hand, betas=poser.betas, expression=poser.expression,
                                            batch=n)
    model = copy.deepcopy(model).to(dtype)
    params = {k: v.to(dtype) for k, v in params.items()}
    chain = _HandChain(model, side)
    _, sh, el, wr = ARM_CHAIN[side]
    kk = len(chain.joints)

    def get_theta(p: dict[str, torch.Tensor]) -> torch.Tensor:  # [N, K, 3]
        bp = p["body_pose"].reshape(n, 21, 3)
        return torch.cat([bp[:, [sh - 1, el - 1, wr - 1]], p[hand_key].reshape(n, 15, 3)], 1)

    def set_theta(p: dict[str, torch.Tensor], th: torch.Tensor) -> dict[str, torch.Tensor]:
        bp = p["body_pose"].reshape(n, 21, 3).clone()
        bp[:, [sh - 1, el - 1, wr - 1]] = th[:, :3]
        return {**p, "body_pose": bp.reshape(n, 63), hand_key: th[:, 3:].reshape(n, 45)}

    if c.pre_snap is not None:
        params = snap_hand(model, params, sets, side, object_field, c.pre_snap, receptacle_field=receptacle_field)
    theta0 = get_theta(params).clone()
    r0_t = axis_angle_to_matrix(theta0).transpose(-1, -2)
    prior_w = torch.cat([torch.full((3,), c.w_arm), torch.full((3,), c.w_arm), torch.full((3,), c.w_wrist),
                         torch.full((45,), c.w_fingers)]).to(dtype)  # [3K]
    h = model.shaped.shape[1]
    palm_side = torch.zeros(h, dtype=torch.bool)
    palm_side[torch.as_tensor(sets.contact, dtype=torch.long)] = True
    finger = torch.as_tensor(sets.finger if len(sets.finger) == h else np.full(h, -1), dtype=torch.long)
    finger_masks = torch.stack([finger == k for k in range(5)])  # [5, H]
    calibrate = getattr(object_field, "calibrate", None)
    total = profile.contact_iterations
    cleanup = min(c.cleanup, max(total - 1, 0))
    n_pull = total - cleanup

    def distances(v: torch.Tensor):
        x = v.detach().float().requires_grad_(True)
        d = object_field(x)
        (g,) = torch.autograd.grad(d.sum(), x)
        out = {"d": 1000.0 * d.detach().to(dtype), "gd": g.to(dtype)}
        if receptacle_field is not None:
            y = v.detach().float().requires_grad_(True)
            r = receptacle_field(y)
            (gr,) = torch.autograd.grad(r.sum(), y)
            out.update(r=1000.0 * r.detach().to(dtype), gr=gr.to(dtype))
        return out

    def residuals(dist: dict, pull: torch.Tensor, margin: float, th: torch.Tensor, w_pen: float):
        """Per-vertex residuals and their derivative with respect to the signed distance; the prior's."""
        d = dist["d"]
        z = (-d - margin) / c.pen_soft_mm
        pen = c.pen_soft_mm * torch.nn.functional.softplus(z)
        dpen = -torch.sigmoid(z)
        gap = torch.relu(d - c.attract_target_mm)
        e = torch.exp(-gap / c.attract_sigma_mm)
        att = pull * c.attract_sigma_mm * (1.0 - e)
        res = {"pen": (pen, dpen, w_pen), "att": (att, pull * e * (gap > 0).to(d.dtype), c.w_attract)}
        if "r" in dist:
            rp = torch.relu(-dist["r"])
            res["rec"] = (rp, -(rp > 0).to(d.dtype), c.w_receptacle)
        prior = matrix_to_axis_angle(r0_t @ axis_angle_to_matrix(th)).reshape(n, -1)  # R = R₀·exp(prior)
        cost = sum(w * (r ** 2).sum(1) for r, _, w in res.values()) + (prior_w * prior ** 2).sum(1)
        return res, prior, cost

    def select(dist: dict, cleaning: bool) -> torch.Tensor:
        d = dist["d"]
        if cleaning:  # hold what touches, pull nothing new
            return (palm_side[None] & (d < c.cleanup_band_mm)).to(d.dtype)
        touching = ((d <= 1.0)[:, None, :] & finger_masks[None]).any(-1)  # [N, 5]
        closing = (finger_masks[None] & ~touching[..., None]).any(1)  # vertices of fingers touching nothing
        radius = torch.where(closing, c.closing_radius_mm, c.attract_radius_mm)
        return (palm_side[None] & (d < radius)).to(d.dtype)

    def release_fingers(th: torch.Tensor) -> torch.Tensor:
        """Open each finger that is still in the object (joint angles scaled towards the flat hand) by the least
        of a few amounts that takes it out, to close again from outside."""

        def inside(dd: dict) -> torch.Tensor:  # [N, 5] vertices in the object (or the receptacle), per finger
            bad = dd["d"] <= -1.0
            if "r" in dd:
                bad = bad | (dd["r"] <= 0.0)
            return (bad[:, None, :] & finger_masks[None]).sum(-1)

        stuck = inside(dist)
        if not bool((stuck > 0).any()):
            return th
        best = stuck.clone()
        choice = torch.zeros(n, 5, dtype=dtype)
        for r in c.release_steps:
            scale = torch.where(stuck > 0, 1.0 - r, 1.0).to(dtype)  # [N, 5]
            tr = th.clone()
            tr[:, 3:] = tr[:, 3:] * scale.repeat_interleave(3, 1)[..., None]
            count = inside(distances(chain.pose(set_theta(params, tr), side)["vertices"]))
            better = (stuck > 0) & (count < best) & (best > 0)
            best = torch.where(better, count, best)
            choice = torch.where(better, torch.full_like(choice, r), choice)
        out = th.clone()
        out[:, 3:] = out[:, 3:] * (1.0 - choice).repeat_interleave(3, 1)[..., None]
        return out

    theta = theta0.clone()
    p_cur = set_theta(params, theta)
    state = chain.pose(p_cur, side)
    dist = distances(state["vertices"])
    lam = torch.full((n,), c.damping, dtype=dtype)
    probe = torch.arange(0, h, 3)  # the vertices whose motion the trust region bounds
    eye = torch.eye(3 * kk, dtype=dtype)
    it = -1
    pull = select(dist, False)
    for it in range(total):
        cleaning = it >= n_pull
        if it in c.release_at and not cleaning:
            theta = release_fingers(theta)
            state = chain.pose(set_theta(params, theta), side)
            dist = distances(state["vertices"])
            lam = torch.full((n,), c.damping, dtype=dtype)
        if cleaning and it == n_pull and calibrate is not None:
            calibrate(state["vertices"])
            dist = distances(state["vertices"])
        if not cleaning or it == n_pull:
            pull = select(dist, cleaning)
        margin = c.cleanup_margin_mm if cleaning else c.pen_margin_mm
        w_pen = c.w_pen * (c.cleanup_pen_factor if cleaning else 1.0)
        res, prior, cost = residuals(dist, pull, margin, theta, w_pen)
        # Gauss–Newton normal equations: J = ∂r/∂d · 1000·(u·∂v/∂δ) for each vertex residual, identity for the prior
        a_mat = torch.diag_embed(prior_w.expand(n, -1)).clone()
        g_vec = prior_w * prior
        for key, (r, dr, w) in res.items():
            rows = torch.nonzero((dr.abs() > 1e-6).any(0)).reshape(-1)  # vertices this term moves, any sample
            if len(rows) == 0:
                continue
            u = dist["gr" if key == "rec" else "gd"][:, rows]
            jac = 1000.0 * chain.jacobian(state, u, rows) * dr[:, rows, None]
            a_mat = a_mat + w * torch.einsum("bhi,bhj->bij", jac, jac)
            g_vec = g_vec + w * torch.einsum("bh,bhi->bi", r[:, rows], jac)
        diag = torch.diag_embed(torch.diagonal(a_mat, dim1=1, dim2=2))
        # a trust region: more damping until no vertex moves more than max_move (to first order:
        # Σ_k ω_k × (P_k − W_k·J_k), ω_k = R_k·δ_k); the damping that fits is where the next iteration starts
        lam_try = lam.clone()
        for _ in range(8):
            step = -torch.linalg.solve(a_mat + lam_try[:, None, None] * diag + 1e-9 * eye, g_vec[..., None])[..., 0]
            move = chain.motion(state, step.reshape(n, kk, 3), probe).norm(dim=-1).amax(1)
            too_far = move > c.max_move_mm
            if not bool(too_far.any()):
                break
            lam_try = torch.where(too_far, lam_try * 4.0, lam_try)
        step = step * torch.clamp(c.max_move_mm / move.clamp_min(1e-12), max=1.0)[:, None]
        lam = lam_try
        predicted = -(g_vec * step).sum(1) - 0.5 * (step[:, None] @ (a_mat @ step[..., None]))[:, 0, 0]
        step = step.reshape(n, kk, 3)
        th_new = _continue(matrix_to_axis_angle(axis_angle_to_matrix(theta) @ axis_angle_to_matrix(step)), theta)
        p_new = set_theta(params, th_new)
        state_new = chain.pose(p_new, side)
        dist_new = distances(state_new["vertices"])
        _, _, cost_new = residuals(dist_new, pull, margin, th_new, w_pen)
        # gain ratio: the actual decrease over the one the quadratic model promised (its cost is Σw·r², its
        # gradient 2·g, its Hessian 2·A, so the promise is 2·predicted)
        gain = (cost - cost_new) / (2.0 * predicted).clamp_min(1e-12)
        better = cost_new < cost
        lam = torch.where(gain > 0.75, lam / 3.0, torch.where(gain < 0.25, lam * 2.0, lam)).clamp(1e-6, 1e4)
        lam = torch.where(better, lam, lam * 2.0).clamp(1e-6, 1e4)
        theta = torch.where(better[:, None, None], th_new, theta)
        for key in state:
            state[key] = torch.where(better.reshape(-1, *([1] * (state[key].dim() - 1))), state_new[key], state[key])
        for key in dist:
            dist[key] = torch.where(better.reshape(-1, *([1] * (dist[key].dim() - 1))), dist_new[key], dist[key])
        if trace is not None:
            trace.append({"it": it, "cost": torch.where(better, cost_new, cost).tolist(), "damping": lam.tolist(),
                          "contact": (dist["d"] <= 1.0).sum(1).tolist(), "pen": (dist["d"] <= -1.0).sum(1).tolist()})
        if progress is not None:
            progress("optimisation:contact", it + 1, total)
    params = set_theta(params, theta)
    if c.snap is not None:
        for snap in (*c.coarse, c.snap):
            params = snap_hand(model, params, sets, side, object_field, snap, receptacle_field=receptacle_field)
    return {k: v.detach().to(out_dtype) for k, v in params.items()}, it + 1


def _repeated(model: SubsetSmplx, k: int) -> SubsetSmplx:
    """The same subset model for a batch with each sample repeated ``k`` times (shares the weights)."""
    out = copy.copy(model)
    out._buffers = dict(model._buffers)
    out.shaped = model.shaped.repeat_interleave(k, 0)
    out.rest_joints = model.rest_joints.repeat_interleave(k, 0)
    out.batch = model.batch * k
    return out


def snap_hand(model: SubsetSmplx, params: dict[str, torch.Tensor], sets: BodyIndexSets, side: str, object_field,
              config: HandSnapConfig, *, receptacle_field=None) -> dict[str, torch.Tensor]:
    """Settle the grasping hand by a discrete search scored as the metrics count (:class:`HandSnapConfig`).

    Each round: the whole hand shifted along its palm direction (shoulder, elbow and wrist turned so that the
    hand translates without turning, to first order), the best shift kept; then each depth level of the fingers
    (proximal, middle, distal): every finger's joint scaled by each of ``scales`` (< 1 opens, > 1 curls), all
    candidates posed in one batch, each joint keeping the scale that scores best over the vertices it moves.
    With ``normal_mm`` the shifts also include moves out along the object's mean normal at the hand's deepest
    vertices (a hand stuck sideways in the object, which no curl or palm shift frees). Equal scores keep the
    candidate nearest to no change (``prefer_still``). Distances are ``object_field.metric`` (the metrics' own
    signed distance within a few mm, numpy, m), else ``reference``, else the field itself."""
    c = config
    n = params["transl"].shape[0]
    hand_key = f"{side}_hand_pose"
    dist_fn = getattr(object_field, "metric", None) or getattr(object_field, "reference", None)
    if dist_fn is None:
        def dist_fn(x: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return object_field(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
    models = {1: model}
    fresh = getattr(object_field, "fresh", None)
    normal_field = fresh() if fresh is not None else object_field  # its own lookups: the caller's stay as they are

    def forward(p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        k = p["transl"].shape[0] // n
        if k not in models:
            models[k] = _repeated(model, k)
        return models[k](**{key: v for key, v in p.items() if key not in ("betas", "expression")})

    def score(v: torch.Tensor, mask: np.ndarray) -> np.ndarray:
        """Scores [B, H] of vertices v [B, H, 3] where ``mask`` (0 elsewhere)."""
        out = np.zeros(mask.shape)
        if mask.any():
            pts = v.detach()[torch.as_tensor(mask)]
            sd = 1000.0 * np.asarray(dist_fn(pts.double().numpy()), dtype=np.float64).reshape(-1)
            sc = vertex_scores(torch.as_tensor(sd), band=1.0, deeper=c.deeper_mm, cap=c.cap_mm, w_deep=c.w_deep,
                               w_deeper=c.w_deeper, reward_out=c.reward_out_mm).numpy()
            if receptacle_field is not None:
                with torch.no_grad():
                    sc = sc - (1.0 + c.w_deep) * (receptacle_field(pts.float()) < 0.0).numpy()
            out[mask] = sc
        return out

    h = model.shaped.shape[1]
    link = model.weights.argmax(1).numpy()
    first = 25 if side == "left" else 40
    finger_of = np.where((link >= first) & (link < first + 15), (link - first) // 3, -1)
    level_of = np.where(finger_of >= 0, (link - first) % 3, -1)
    inner = np.zeros(h, dtype=bool)
    inner[np.asarray(sets.contact, dtype=np.int64)] = True
    palm = finger_of < 0
    front, back = torch.as_tensor(np.flatnonzero(palm & inner)), torch.as_tensor(np.flatnonzero(palm & ~inner))
    scales = np.asarray(c.scales, dtype=np.float64)
    scales_t = torch.as_tensor(scales, dtype=params["transl"].dtype)
    # equal scores: the candidate nearest to no change (else argmax takes the first, the most open scale or the
    # most negative shift, even for a finger with nothing near); the palm's moves are the shifts, then the normal's
    steps = np.abs(np.log(scales))
    tie = 1e-3 * steps / max(float(steps.max()), 1e-12)
    shift_mm = np.abs(np.asarray(c.shifts_mm, dtype=np.float64))
    move_tie = np.concatenate([1e-3 * shift_mm / max(float(shift_mm.max(initial=0.0)), 1e-12),
                               1e-3 * np.abs(np.asarray(c.normal_mm, dtype=np.float64)) / 10.0])
    if not c.prefer_still:
        tie, move_tie = np.zeros_like(tie), np.zeros_like(move_tie)
    shifts = torch.as_tensor(c.shifts_mm, dtype=params["transl"].dtype) * 1e-3
    normal_steps = torch.as_tensor(c.normal_mm, dtype=params["transl"].dtype) * 1e-3
    rows = torch.arange(n)
    p = dict(params)
    with torch.no_grad():
        for _ in range(c.rounds):
            v0, _ = forward(p)
            sd0 = 1000.0 * np.asarray(dist_fn(v0.reshape(-1, 3).double().numpy())).reshape(n, h)
            near = np.abs(sd0) < c.reach_mm
            if len(shifts) and len(front) and len(back):
                if sets.palm_pair is not None:
                    d = v0[:, sets.palm_pair[1]] - v0[:, sets.palm_pair[0]]
                else:
                    d = v0[:, front].mean(1) - v0[:, back].mean(1)
                d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
                moves = d[:, None] * shifts[None, :, None]  # [n, m, 3]
                if len(normal_steps):  # and out along the object's mean normal at the deepest vertices
                    nd = _out_direction(normal_field, v0, sd0, c.cap_mm)
                    moves = torch.cat([moves, nd[:, None] * normal_steps[None, :, None]], 1)
                m = moves.shape[1]
                moves = moves.reshape(n * m, 3)
                arm = arm_translation(model, p, side).repeat_interleave(m, 0)
                cand = translate_hand({key: v.repeat_interleave(m, 0) for key, v in p.items()}, side, arm, moves)
                v, _ = forward(cand)
                s = score(v, np.repeat(near, m, 0)).reshape(n, m, h).sum(-1) - move_tie
                best = torch.as_tensor(s.argmax(1))
                p = translate_hand(p, side, arm.reshape(n, m, 3, 3, 3)[rows, best], moves.reshape(n, m, 3)[rows, best])
            hp = p[hand_key].reshape(n, 15, 3).clone()
            for lvl in range(3):
                cols = [3 * f + lvl for f in range(5)]
                fac = scales_t[None, :, None].expand(n, -1, 5)
                k = fac.shape[1]
                cand_hp = hp[:, None].repeat(1, k, 1, 1)
                cand_hp[:, :, cols] = cand_hp[:, :, cols] * fac[..., None]
                cand = {key: v.repeat_interleave(k, 0) for key, v in p.items()}
                cand[hand_key] = cand_hp.reshape(n * k, 45)
                v, _ = forward(cand)
                moved = level_of >= lvl  # the vertices this level's joints move (palm: −1)
                s = score(v, np.repeat(near & moved[None], k, 0)).reshape(n, k, h)
                for f in range(5):
                    total = s[:, :, (finger_of == f) & moved].sum(-1) - tie  # [n, k]
                    best = torch.as_tensor(total.argmax(1))
                    hp[:, 3 * f + lvl] = hp[:, 3 * f + lvl] * fac[rows, best, f][:, None]
            p = {**p, hand_key: hp.reshape(n, 45)}
    return p


def _out_direction(object_field, v: torch.Tensor, sd_mm: np.ndarray, cap_mm: float) -> torch.Tensor:
    """Unit directions [n, 3]: the mean outward normal (field gradient) over each sample's vertices at 1 mm or
    deeper, weighted by depth (capped at ``cap_mm``); where none is that deep, over those within 1 mm (zero where
    neither: no move)."""
    sd = torch.as_tensor(sd_mm, dtype=v.dtype)
    w = (-sd).clamp(min=0.0, max=cap_mm) * (sd <= -1.0)
    w = torch.where(w.sum(1, keepdim=True) > 0, w, (sd.abs() <= 1.0).to(v.dtype))
    sel = torch.nonzero(w > 0, as_tuple=True)  # only these vertices' gradients are needed
    out = torch.zeros(v.shape[0], 3, dtype=v.dtype)
    if len(sel[0]):
        x = v.detach()[sel].float().requires_grad_(True)
        with torch.enable_grad():
            (g,) = torch.autograd.grad(object_field(x).sum(), x)
        out.index_add_(0, sel[0], w[sel][:, None] * g.to(v.dtype))
    return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-12)


ARM_DAMPING_M2 = 1e-4  # bounds the arm's turn to about 50 rad per metre of hand translation along a straight arm


def arm_translation(model: SubsetSmplx, params: dict[str, torch.Tensor], side: str) -> torch.Tensor:
    """Joint-frame steps [B, 3, 3, 3] of the ``side`` shoulder, elbow and wrist per metre of hand translation
    (step_k = map[:, k] @ t): the least-norm shoulder and elbow turns ω that move the wrist by t, and the wrist
    turned back by −Σω so that the hand does not turn (all to first order; shorter along a nearly straight arm)."""
    _, sh, el, wr = ARM_CHAIN[side]
    b = model.batch
    dtype = model.shaped.dtype
    g_rot, joints = model.tree.chain(axis_angle_to_matrix(full_pose(params, b, dtype)), model.rest_joints)
    a = torch.cat([-_skew(joints[:, wr] - joints[:, sh]), -_skew(joints[:, wr] - joints[:, el])], -1)  # [B, 3, 6]
    # [B, 6, 3]: world ω per unit t, damped where the arm is nearly straight (no turn moves the wrist along it)
    w = a.transpose(1, 2) @ torch.linalg.inv(a @ a.transpose(1, 2) + ARM_DAMPING_M2 * torch.eye(3, dtype=dtype))
    worlds = torch.stack([w[:, :3], w[:, 3:], -(w[:, :3] + w[:, 3:])], 1)  # [B, 3 joints, 3, 3]
    return g_rot[:, [sh, el, wr]].transpose(-1, -2) @ worlds  # δ_k = R_kᵀ ω_k


def translate_hand(params: dict[str, torch.Tensor], side: str, arm: torch.Tensor, t: torch.Tensor
                   ) -> dict[str, torch.Tensor]:
    """``params`` with the arm turned by the steps of :func:`arm_translation` (``arm``) for hand translations
    t [B, 3] (m)."""
    steps = torch.einsum("bkij,bj->bki", arm, t.to(arm.dtype)).to(params["body_pose"].dtype)
    bp = params["body_pose"].reshape(-1, 21, 3).clone()
    for i, j in enumerate(ARM_CHAIN[side][1:]):
        old = bp[:, j - 1]
        bp[:, j - 1] = _continue(matrix_to_axis_angle(axis_angle_to_matrix(old) @ axis_angle_to_matrix(steps[:, i])),
                                 old)
    return {**params, "body_pose": bp.reshape(-1, 63)}


def _skew(x: torch.Tensor) -> torch.Tensor:
    """[..., 3] → the cross-product matrices [..., 3, 3] (skew(x)·y = x × y)."""
    z = torch.zeros_like(x[..., 0])
    return torch.stack([torch.stack([z, -x[..., 2], x[..., 1]], -1), torch.stack([x[..., 2], z, -x[..., 0]], -1),
                        torch.stack([-x[..., 1], x[..., 0], z], -1)], -2)


WRISTS = {"right": RIGHT_WRIST, "left": LEFT_WRIST}
