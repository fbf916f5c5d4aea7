"""The ReachingField's standing-place stage: keep the directions from whose standing place a balanced body of the
requested size can reach the object, and weight them by how many ways it can.

For each direction the wrist sits a hand's length out of the object along it. Its height against the body's own
measures says whether the arm can get there at all, the forearm turned from the approach by up to the wrist's range:
an elbow still above what the body's stretched shoulder and upper arm reach is ``too_high_for_body``, one still nearer
the floor than balanced bodies bring it ``too_low_balanced``. Otherwise the balanced bodies of the reach envelope
(:mod:`~service.core.standing.envelope`) nearest in wrist height and arm elevation (the arm along the direction, as
CReach is asked for it), scaled to the body, are stood there one by one: the share whose parts stay clear of the
receptacle (:mod:`~service.core.standing.occupancy`) is the direction's reach share; below ``min_share`` the body
would have to stand farther off than it can reach from: ``too_far_for_body``. Where the envelope holds no body near
the direction it gives no verdict: the direction keeps the share of a typical kept one. The kept directions'
probabilities are the paper's height weights times their reach share.
When every direction would go, the best ones are kept and ``stats["body_reach_fallback"]`` says so."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from service.core.cache import once_per
from service.core.geometry.scene import ObstacleScene
from service.core.reaching_field import Hand, ReachingField, ReachingFieldConfig, compute_reaching_field
from service.core.standing.body_size import BodySize
from service.core.standing.envelope import ReachEnvelope, load_envelope
from service.core.standing.occupancy import occupancy

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle

REASONS = ("too_high_for_body", "too_low_balanced", "too_far_for_body")
KEPT = -1


@dataclass(frozen=True)
class BodyReachConfig:
    """Numbers of the stage (their measurements: docs/decisions/standing-places-reachability.md)."""

    neighbours: int = 24  # envelope bodies stood at each direction
    clearance_m: float = 0.02  # a body part this close to the receptacle collides
    min_share: float = 0.05  # fewer of the neighbours fit: too far for the body
    shoulder_raise: float = 1.15  # the highest shoulder of a stretching body, times its rest height
    elbow_floor: float = 0.10  # the lowest elbow of a balanced body, times its height
    palm_to_wrist_m: float = 0.07  # the wrist lies this far beyond the object's extent along the direction
    wrist_slack_deg: float = 30.0  # the forearm may leave the approach by this much towards a reachable elbow
    coverage: float = 2.0  # the neighbours' mean distance (envelope units) beyond which the envelope gives no verdict
    fallback_share: float = 0.1  # share of the directions kept when every one would be dropped


@dataclass
class DirectionReach:
    """Per direction of a field: its reach share [K] (0–1; 0 where the arm cannot get there), the reason it goes
    (index into ``REASONS``, ``KEPT``) [K], the mean number of colliding cells of its neighbours [K] and the elbow's
    excess (these two rank directions no body reaches)."""

    share: np.ndarray
    reason: np.ndarray
    collisions: np.ndarray
    judged: np.ndarray  # [K] whether the envelope holds balanced bodies near the direction (else a neutral share)
    excess_m: np.ndarray  # [K] how far the elbow lies above or below what the body's arm reaches (0 within)


def wrist_distances(object_vertices: np.ndarray, directions: np.ndarray, palm_to_wrist_m: float) -> np.ndarray:
    """How far out of the bounding-box centre along each direction [K, 3] the wrist lies: the box's extent along it
    plus ``palm_to_wrist_m``."""
    v = np.asarray(object_vertices, dtype=np.float64)
    half = 0.5 * (v.max(0) - v.min(0))
    return np.abs(directions) @ half + palm_to_wrist_m


def direction_reach(field: ReachingField, scene: ObstacleScene, object_vertices: np.ndarray, size: BodySize,
                    envelope: ReachEnvelope, config: BodyReachConfig = BodyReachConfig()) -> DirectionReach:
    """:class:`DirectionReach` of every direction of ``field`` for a body of ``size``."""
    d = field.directions
    k = len(d)
    big_h = size.height_m
    t = wrist_distances(object_vertices, d, config.palm_to_wrist_m)
    wrist_z = field.centre[2] + t * d[:, 2]
    out_along = t * np.sqrt(np.clip(1.0 - d[:, 2] ** 2, 0.0, 1.0))
    elevation = np.degrees(np.arcsin(np.clip(d[:, 2], -1.0, 1.0)))
    # The forearm may turn from the approach within the wrist's range: the lowest and the highest elbow it allows.
    down = np.radians(np.clip(elevation - config.wrist_slack_deg, -90.0, 90.0))
    up = np.radians(np.clip(elevation + config.wrist_slack_deg, -90.0, 90.0))
    above = wrist_z + size.forearm_m * np.sin(down) - (config.shoulder_raise * size.shoulder_m + size.upper_arm_m)
    below = config.elbow_floor * big_h - (wrist_z + size.forearm_m * np.sin(up))
    reason = np.full(k, KEPT)
    reason[above > 0] = REASONS.index("too_high_for_body")
    reason[below > 0] = REASONS.index("too_low_balanced")

    share = np.zeros(k)
    collisions = np.zeros(k)
    judged = np.ones(k, bool)
    reachable = np.flatnonzero(reason == KEPT)  # only these need standing places (the others rank by the excess)
    if len(reachable):
        uniq, inverse = np.unique(np.round(field.horizontal_directions[reachable], 9), axis=0, return_inverse=True)
        uniq = uniq / np.linalg.norm(uniq, axis=1, keepdims=True)
        azimuth = np.zeros(k, np.intp)
        azimuth[reachable] = inverse.reshape(-1)
        occ = occupancy(scene, field.centre, uniq, big_h, field.hand)
        # Directions of one elevation (a ring of the grid) share their neighbours: the envelope bodies nearest to
        # the ring's median wrist height, with the arm along the direction (as CReach is asked for it).
        rings, ring_of = np.unique(np.round(elevation[reachable], 3), return_inverse=True)
        ring_of = ring_of.reshape(-1)
        for g in range(len(rings)):
            members = reachable[ring_of == g]
            idx, dist = envelope.neighbours(np.median(wrist_z[members])[None] / big_h, rings[g:g + 1],
                                            config.neighbours)
            near = envelope.near[idx[0]].reshape(len(idx[0]), -1)  # [n, cells] /H, NaN where no body part
            far = envelope.far[idx[0]].reshape(len(idx[0]), -1)
            body, cell = np.nonzero(np.isfinite(near))  # the (neighbour, cell) pairs with a body part
            lo = near[body, cell] * big_h - config.clearance_m
            hi = far[body, cell] * big_h + config.clearance_m
            colliding = occ.colliding_cells(azimuth[members], out_along[members], body, cell, lo, hi, len(idx[0]))
            share[members] = (colliding == 0).mean(axis=1)
            collisions[members] = colliding.mean(axis=1)
            judged[members] = dist.mean() <= config.coverage
    reason[(reason == KEPT) & judged & (share < config.min_share)] = REASONS.index("too_far_for_body")
    known = judged & (reason == KEPT)
    # No balanced body of the envelope near the direction (the reach data samples arm elevations in a band per wrist
    # height): no verdict, and the share of a typical kept direction.
    share = np.where(judged, share, float(np.median(share[known])) if known.any() else 0.5)
    return DirectionReach(share=share, reason=reason, collisions=collisions, judged=judged,
                          excess_m=np.maximum(np.maximum(above, below), 0.0))


def for_body(field: ReachingField, scene: ObstacleScene, object_vertices: np.ndarray, size: BodySize,
             envelope: ReachEnvelope, config: BodyReachConfig = BodyReachConfig()) -> ReachingField:
    """``field`` without the directions a body of ``size`` cannot use, reweighted by reach share (see the module's
    docstring); ``stats`` gains ``counts.body_reach``, ``dropped`` (per reason), ``body`` and
    ``body_reach_fallback``."""
    reach = direction_reach(field, scene, object_vertices, size, envelope, config)
    keep = reach.reason == KEPT
    fallback = not keep.any()
    if fallback:  # the best: the elbow nearest to the arm's reach, then the largest share, the fewest collisions
        order = np.lexsort((reach.collisions, -reach.share, np.round(reach.excess_m, 4)))
        keep = np.zeros(len(order), bool)
        keep[order[:max(1, math.ceil(config.fallback_share * len(order)))]] = True
    weight = field.probabilities[keep] * np.maximum(reach.share[keep], 1e-6)
    dropped = {name: int((reach.reason == i).sum()) for i, name in enumerate(REASONS)}
    counts = {**field.stats.get("counts", {}), "body_reach": int(keep.sum())}
    stats = {**field.stats, "counts": counts, "dropped": dropped, "body": size.as_dict(),
             "body_reach_fallback": fallback, "body_reach_unjudged": int((~reach.judged & keep).sum()),
             "reach_share_mean": float(reach.share[keep].mean())}
    if fallback:
        stats["body_reach_note"] = (f"no direction lets a balanced {size.height_m:.2f} m body reach the object; kept "
                                    f"the {int(keep.sum())} nearest to reachable")
    return replace(field, directions=field.directions[keep], horizontal_directions=field.horizontal_directions[keep],
                   probabilities=weight / weight.sum(), stats=stats)


def envelope_of(bundle: ModelBundle) -> ReachEnvelope:
    """The shipped reach envelope, read once per bundle."""
    return once_per(bundle, "reach-envelope", load_envelope)


def reaching_field_for_body(bundle: ModelBundle, object_vertices: np.ndarray, scene: ObstacleScene, hand: Hand,
                            size: BodySize | None, config: ReachingFieldConfig = ReachingFieldConfig(),
                            reach: BodyReachConfig = BodyReachConfig()) -> ReachingField:
    """The object's ReachingField (filters 1–4 and the height weights), then, for a body of ``size`` (None: the
    paper's field as it is), the standing-place stage (:func:`for_body`)."""
    field = compute_reaching_field(object_vertices, scene, hand, config)
    if size is None:
        return field
    return for_body(field, scene, object_vertices, size, envelope_of(bundle), reach)
