"""The terms of the stage 1 and stage 2 objectives and their weights (research notes §3.3–3.6), per sample::

    stage 1: 1000·penetration + 1·floor + 20·pose prior + 20·hand(factor 10) + 1·gaze + 1·posture
    stage 2: 2000·hand(factor 50) + 1·|Δshoulder|² + 0.8·|Δelbow|² + 0.6·|Δwrist|²

*floor* is |lowest vertex z|, *pose prior* the mean squared difference to CReach's body pose, *posture* −cos between
the initial and current :func:`posture_vector`; stage 2's priors hold the arm to its stage-1 result.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from service.core.wholebody.balance import StandingTerms
from service.core.wholebody.poser import Poser

PEN_THRESHOLD = 0.005  # on the signed *squared* distance, m² (≈ 7 cm), as the reference
WEIGHTS_STAGE1 = {"penetration": 1000.0, "floor": 1.0, "pose_prior": 20.0, "hand": 20.0, "gaze": 1.0,
                  "posture": 1.0}
# with the standing terms (Profile.balance; docs/decisions/wholebody-balance.md), which also raise the hand's weight
# so that the guide still wins
WEIGHTS_STANDING = {"balance": 300.0, "legs": 1000.0, "lean": 40.0, "head": 1000.0, "hand": 60.0}


def stage1_weights(balance: bool) -> dict[str, float]:
    """Stage 1's term weights: the published ones, with the standing terms' when ``balance``."""
    return {**WEIGHTS_STAGE1, **WEIGHTS_STANDING} if balance else dict(WEIGHTS_STAGE1)
HAND_FACTOR_STAGE1 = 10.0
WEIGHTS_STAGE2 = {"hand": 2000.0, "shoulder": 1.0, "elbow": 0.8, "wrist": 0.6}
HAND_FACTOR_STAGE2 = 50.0


def _graph(adjacency: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Both directions of the simplified vertices' edges, as (source, destination) arrays."""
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
    """Receptacle penetration per sample from signed distances sd [N, P] of the ~600 simplified vertices to the
    receptacle (its differentiable grid, :mod:`service.core.geometry.distance_field`; §3.5): with σ = s·d², Σ|min(σ −
    threshold, 0)|/P, plus Σσ/P over the vertices that penetrating ones cut off from the body's largest outside
    component (the disconnected-parts term pulls them back).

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


class Stage1Terms:
    """Stage 1's terms per sample ({name: [N]}) of a batch's parameters, in torch: the reference objective (the
    ``paper`` profile's, and the one :mod:`~service.core.wholebody.compiled_stage1` is checked against).
    ``floored``: every vertex set (and the joints) moved down by the lowest floor vertex's height first."""

    def __init__(self, poser: Poser, field: Callable[[torch.Tensor], torch.Tensor],
                 edges: tuple[np.ndarray, np.ndarray], prior: torch.Tensor, guide: torch.Tensor,
                 emphasis: torch.Tensor, target: torch.Tensor, h0: torch.Tensor, standing: StandingTerms | None,
                 floored: bool) -> None:
        self.poser, self.field, self.edges, self.prior, self.guide = poser, field, edges, prior, guide
        self.emphasis, self.target, self.h0, self.standing, self.is_floored = emphasis, target, h0, standing, floored
        self.cut_cache: dict = {}

    @staticmethod
    def floored(out: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Every vertex set moved down by the lowest floor vertex's height [N] (differentiably), and that height."""
        lift = out["floor"][..., 2].min(1).values
        drop = torch.zeros(len(lift), 1, 3, dtype=lift.dtype)
        drop[:, 0, 2] = lift
        return {k: v - drop for k, v in out.items()}, lift

    def __call__(self, p: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = self.poser(p)
        if self.is_floored:
            out, _ = self.floored(out)
        return {
            "penetration": penetration_terms(self.field(out["simplified"]), self.edges, cache=self.cut_cache),
            "floor": out["floor"][..., 2].min(1).values.abs(),
            "pose_prior": ((p["body_pose"] - self.prior) ** 2).mean(1),
            "hand": hand_match(out["hand"], self.guide, self.emphasis, HAND_FACTOR_STAGE1),
            "gaze": gaze_angle(out["gaze"][:, 0], out["gaze"][:, 1], self.target),
            "posture": -(self.h0 * posture_vector(out["joints"])).sum(1),
            **(self.standing(out) if self.standing is not None else {}),
        }
