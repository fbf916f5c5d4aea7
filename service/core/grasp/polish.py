"""The test-time polish of generated grasps: hands sunk into the object backed out along their palm direction, a
few compiled Adam steps (:mod:`~service.core.grasp.adam_steps`), the palm turned exactly onto the requested
direction, then the discrete snap (:mod:`~service.core.grasp.snap`); hands still sunk more than 6 mm (a finger or
the palm through a handle, a ring, a stick) are freed by a last round of their own (:func:`release_sunk`), and
those still deeper than 5 mm are backed out and snapped again (:func:`clear_sunk`); a hand that still touches
nothing by the exact distance is last moved straight onto the object (:func:`touch_in`).

The Adam steps push penetrating vertices out, pull palmar vertices within reach onto the surface, hold the palm
direction and stay near the network's output (optionally out of the receptacle); the snap then settles fingers and
palm on the metric's ±1 mm band, which a balance of forces cannot. Distances are point-to-plane against dense
surface samples (:class:`~service.core.geometry.plane_grid.PlaneGrid`). Why this schedule:
``docs/decisions/grasp-polish.md`` and ``grasp-polish-real-objects.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from service.core import rotations
from service.core.geometry.distance_field import ForbiddenGrid, ReceptacleDistanceField
from service.core.geometry.plane_grid import PlaneGrid
from service.core.grasp.adam_steps import adam_polish
from service.core.grasp.hand import HandSpec
from service.core.grasp.object import GraspObject
from service.core.grasp.snap import SnapConfig, snap_grasps
from service.core.metrics import CONTACT_THRESHOLD_M as CONTACT_M

# the snap's rounds: two wide ones that reward vertices up to 10 and 4 mm out (bringing fingers and the
# palm onto the surface), then three that settle them on the metrics' ±1 mm band
GRASP_COARSE_SNAP = (SnapConfig(rounds=1, reward_out_m=0.01, scales=(0.7, 0.85, 1.0, 1.15, 1.3, 1.5),
                          shifts_mm=(-4.0, 0.0, 4.0, 8.0, 12.0)),
               SnapConfig(rounds=1, reward_out_m=0.004, scales=(0.8, 0.9, 1.0, 1.1, 1.25),
                          shifts_mm=(-2.0, 0.0, 2.0, 4.0), reach_m=0.012))


GRASP_FINE_SNAP = SnapConfig(rounds=3, reach_m=0.012, scales=(0.85, 0.91, 0.96, 1.0, 1.04, 1.09, 1.16), w_deep=0.8,
                       shifts_mm=(-0.5, 0.0, 0.5), normal_mm=(0.5, 1.0))


# the last round, only for hands with a vertex deeper than its cap (a finger or the palm through a thin part: a
# handle, a ring, a stick): their fingers opened and the hand moved out along the deepest vertex's normal until none
# is, scored as the snap scores (no extra weight past 2.5 mm: the cap rules there)
GRASP_RELEASE_SNAP = SnapConfig(rounds=2, scales=(1.0, 0.9, 0.8, 0.65, 0.5, 0.3), shifts_mm=(0.0,),
                                normal_mm=(1.0, 2.0, 3.0, 5.0, 8.0, 12.0), w_deeper=0.0, cap_m=0.006, reach_m=0.05)


@dataclass(frozen=True)
class PolishConfig:
    """Weights and schedule of the test-time polish (see the module docstring). Distances in metres; every
    penalty is a sum over hand vertices, so a weight is a force per vertex."""

    steps: int = 4
    lr_orient: float = 0.045  # Adam, rad (axis-angle), decayed linearly to final_lr_fraction
    lr_transl: float = 0.003  # (larger steps push fingers through thin walls, beyond what the snap recovers)
    lr_pose: float = 0.12
    final_lr_fraction: float = 0.05
    pen_margin_m: float = 0.0008  # penetration counts from here (the metric's threshold is 1 mm)
    pen_quadratic: float = 250.0  # extra quadratic penetration term (per metre): holds back the deepest vertices
    attract_radius_m: float = 0.04  # inner vertices this close to the surface at the start are attracted
    attract_target_m: float = -0.0004  # ... onto this signed distance (just inside the contact band)
    w_pen: float = 5.0
    w_attract: float = 2.0
    w_dir: float = 100.0
    w_pose_prior: float = 0.5
    w_transl_prior: float = 100.0
    w_receptacle: float = 5.0
    backout_depth_m: float | None = 0.005  # first back hands deeper than this out along the approach (None: off)
    backout_max_m: float = 0.04  # ... by at most this much, in steps of backout_step_m
    backout_step_m: float = 0.002
    align_direction: bool = True  # turn each hand so that its palm direction is the requested one, then snap
    coarse: tuple[SnapConfig, ...] = GRASP_COARSE_SNAP  # wide snap rounds before ``snap``: far fingers and the palm in
    snap: SnapConfig | None = GRASP_FINE_SNAP  # the discrete settle afterwards (None: off, and no ``coarse`` either)
    release: SnapConfig | None = GRASP_RELEASE_SNAP  # after ``snap``: hands still sunk past its cap freed (None: off)
    # after ``release``: hands still deeper than this backed out (by the offsets of ``backout_max_m`` and
    # ``backout_step_m``) and snapped again, ``coarse`` then ``snap`` (None: off)
    clear_depth_m: float | None = 0.005
    touch_gap_m: float | None = 0.0005  # a hand that touches nothing at the end moves in to this gap (None: off)

    def adam_arguments(self) -> dict:
        """The schedule and loss of the Adam steps as :func:`~service.core.grasp.adam_steps.adam_polish` takes them
        (learning rates and prior weights per parameter column: root 3, fingers 45, translation 3)."""
        def per_column(values: tuple[float, float, float]) -> np.ndarray:
            return np.concatenate([np.full(n, v) for n, v in zip((3, 45, 3), values, strict=True)])

        return dict(steps=self.steps, lr=per_column((self.lr_orient, self.lr_pose, self.lr_transl)),
                    prior=per_column((self.w_pose_prior, self.w_pose_prior, self.w_transl_prior)),
                    final_lr_fraction=self.final_lr_fraction, pen_margin=self.pen_margin_m,
                    pen_quadratic=self.pen_quadratic, attract_radius=self.attract_radius_m,
                    attract_target=self.attract_target_m, w_pen=self.w_pen, w_attract=self.w_attract,
                    w_dir=self.w_dir, w_receptacle=self.w_receptacle)


def polish_grasps(hand: HandSpec, obj: GraspObject, side: str, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor,
           target_dir: torch.Tensor, *, config: PolishConfig = PolishConfig(),
           receptacle_sdf: ReceptacleDistanceField | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Test-time contact/penetration polish in the network frame (see the module docstring) → (go, hp, tr)."""
    c = config
    signed = obj.plane_distance(side)

    forbidden = ForbiddenGrid.of(receptacle_sdf, mirror_x=side == "left", origin=obj.origin)
    steps = np.arange(0.0, c.backout_max_m + 1e-9, c.backout_step_m)
    if c.backout_depth_m is not None:
        tr = back_out(hand, go, hp, tr, target_dir, signed, steps, c.backout_depth_m)
    go, hp, tr = adam_polish(hand.skinned, hand.palm_pair, hand.inner, signed, go, hp, tr, target_dir,
                             **c.adam_arguments(), forbidden=forbidden)
    target = target_dir / target_dir.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    if c.align_direction:
        go, tr = align_palm_direction(hand, go, hp, tr, target, signed)
    if c.snap is not None:
        for snap in (*c.coarse, c.snap):
            go, hp, tr = snap_grasps(hand.skinned, hand.palm_pair, signed, go, hp, tr, snap, forbidden=forbidden)
    if c.release is not None:
        go, hp, tr = release_sunk(hand, signed, go, hp, tr, c.release, forbidden)
    if c.clear_depth_m is not None:
        hp, tr = clear_sunk(hand, signed, go, hp, tr, target, steps, c.clear_depth_m,
                            () if c.snap is None else (*c.coarse, c.snap), forbidden)
    if c.touch_gap_m is not None:
        tr = touch_in(hand, obj, side, go, hp, tr, c.touch_gap_m, receptacle_sdf=receptacle_sdf)
    return go, hp, tr


def release_sunk(hand: HandSpec, signed: PlaneGrid, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor,
                 config: SnapConfig, forbidden: ForbiddenGrid) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Snap (``config``) only the hands with a vertex deeper than ``config.cap_m`` → (go, hp, tr); the others are
    returned as they are."""
    sunk = sunk_past(hand, signed, go, hp, tr, config.cap_m)
    if not len(sunk):
        return go, hp, tr
    _, h, t = snap_grasps(hand.skinned, hand.palm_pair, signed, go[sunk], hp[sunk], tr[sunk], config,
                          forbidden=forbidden)  # (the snap moves fingers and translation, never the root)
    return (go, *_replaced(hp, tr, sunk, h, t))


def clear_sunk(hand: HandSpec, signed: PlaneGrid, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor,
               target: torch.Tensor, offsets_m: np.ndarray, depth_m: float, snaps: tuple[SnapConfig, ...],
               forbidden: ForbiddenGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Back the hands with a vertex deeper than ``depth_m`` out along their palm direction (:func:`back_out`),
    then settle them again with ``snaps`` → (hp, tr); the others are returned as they are."""
    sunk = sunk_past(hand, signed, go, hp, tr, depth_m)
    if not len(sunk):
        return hp, tr
    h, t = hp[sunk], back_out(hand, go[sunk], hp[sunk], tr[sunk], target[sunk], signed, offsets_m, depth_m)
    for snap in snaps:
        _, h, t = snap_grasps(hand.skinned, hand.palm_pair, signed, go[sunk], h, t, snap, forbidden=forbidden)
    return _replaced(hp, tr, sunk, h, t)


def sunk_past(hand: HandSpec, signed: PlaneGrid, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor,
              depth_m: float) -> torch.Tensor:
    """Indices of the hands with a vertex more than ``depth_m`` inside the object by ``signed``."""
    with torch.no_grad():
        sd, _ = signed(hand.skinned(go, hp, tr))
    return torch.nonzero(sd.amin(1) < -depth_m).flatten()


def _replaced(hp: torch.Tensor, tr: torch.Tensor, rows: torch.Tensor, h: torch.Tensor,
              t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Copies of hp and tr with ``rows`` set to h and t."""
    hp, tr = hp.clone(), tr.clone()
    hp[rows], tr[rows] = h, t
    return hp, tr


def touch_in(hand: HandSpec, obj: GraspObject, side: str, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor,
             gap_m: float, rounds: int = 3, *, receptacle_sdf: ReceptacleDistanceField | None = None) -> torch.Tensor:
    """Move each hand that touches nothing (no vertex within the metrics' 1 mm, by the exact distance) straight
    towards the object, from its nearest vertex to the nearest surface sample, until that vertex is about ``gap_m``
    off → translation [B,3]. Each move is shorter than every vertex's distance, so it pushes none inside. With
    ``receptacle_sdf`` (world points → signed distance) a move is halved, up to twice, until it puts no more
    vertices inside the receptacle than were there, else not made."""
    with torch.no_grad():
        posed = hand.skinned(go, hp, tr)
        plane, _ = obj.plane_distance(side)(posed)
        v = posed.double().numpy()
        # the planes are exact near the surface, so only these vertices can touch (a hand taken here as touching
        # nothing is measured exactly again before it moves)
        maybe = plane.numpy() <= 2 * CONTACT_M
        hand_of = np.nonzero(maybe)[0]
        touching = np.zeros(len(v), dtype=bool)
        # within 1 mm of the surface either side touches: the unsigned distance settles most hands, and only the
        # others need the (costlier) inside test, for vertices deep in the object
        touching[hand_of[obj.unsigned_distance(obj.to_world(v[maybe], side)) <= CONTACT_M]] = True
        unsure = maybe & ~touching[:, None]
        if unsure.any():
            touching[np.nonzero(unsure)[0][obj.signed_distance(obj.to_world(v[unsure], side)) <= CONTACT_M]] = True
        out = tr.detach().double().numpy().copy()
        samples, _, tree = obj.samples_net(side)
        for b in np.flatnonzero(~touching):
            vb = v[b]
            for _ in range(rounds):
                sd = obj.sdf.signed_distance(obj.to_world(vb, side))  # exact: the step must not overshoot
                i = int(sd.argmin())
                if sd[i] <= CONTACT_M:
                    break
                _, j = tree.query(vb[i:i + 1], k=1)
                d = samples[int(j[0])] - vb[i]
                move = d / max(float(np.linalg.norm(d)), 1e-12) * (sd[i] - gap_m)
                move = _outside_receptacle(receptacle_sdf, obj, side, vb, move)
                if move is None:
                    break
                out[b] += move
                vb = vb + move
    return torch.from_numpy(out).to(tr.dtype)


def _outside_receptacle(receptacle_sdf: ReceptacleDistanceField | None, obj: GraspObject, side: str,
                        vertices: np.ndarray, move: np.ndarray) -> np.ndarray | None:
    """``move``, or the first of its half and quarter that puts no more of ``vertices`` (network frame) inside the
    receptacle than are there already; None when each does."""
    if receptacle_sdf is None:
        return move
    inside = int((receptacle_sdf.signed_distance(obj.to_world(vertices, side)) < 0.0).sum())
    for scale in (1.0, 0.5, 0.25):
        if int((receptacle_sdf.signed_distance(obj.to_world(vertices + scale * move, side)) < 0.0).sum()) <= inside:
            return scale * move
    return None


def back_out(hand: HandSpec, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor, target: torch.Tensor,
             signed: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]], offsets_m: np.ndarray,
             depth_m: float) -> torch.Tensor:
    """Back hands out of the object along their palm direction → translation [B,3]. A hand with no vertex deeper
    than ``depth_m`` stays; another moves by the smallest of ``offsets_m`` that leaves none deeper while a vertex
    still touches (within the metrics' 1 mm), else by the touching one that leaves the deepest vertex shallowest,
    else not at all. A network that misjudges an unfamiliar object's extent can put a hand centimetres inside it,
    beyond what the polish's small steps recover."""
    with torch.no_grad():
        v = hand.skinned(go, hp, tr)
        t = target / target.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        s = torch.as_tensor(offsets_m, dtype=v.dtype)
        b, k = v.shape[0], len(s)
        shifted = v[:, None] - s[None, :, None, None] * t[:, None, None, :]  # [B,K,V,3]
        sd, _ = signed(shifted.reshape(b * k, -1, 3))
        sd = sd.reshape(b, k, -1)
        deepest = (-sd).amax(-1)
        touching = (sd.abs() <= CONTACT_M).any(-1)
        ok = (touching | (s == 0)[None]) & (deepest <= depth_m)  # a hand shallow enough where it is stays
        shallowest = torch.where(touching, deepest, torch.inf).argmin(1)
        pick = torch.where(ok.any(1), ok.float().argmax(1), torch.where(touching.any(1), shallowest, 0))
    return tr - s[pick][:, None].to(tr.dtype) * t.to(tr.dtype)


def align_palm_direction(hand: HandSpec, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor, target: torch.Tensor,
                         signed: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Turn each hand (right-hand network-frame go [B,3], tr [B,3]) by the smallest rotation that makes its palm
    direction the target [B,3] exactly → (go, tr). The pivot is the centroid of the vertices nearest the surface, so
    the contacts move least."""
    with torch.no_grad():
        v = hand.skinned(go, hp, tr)
        d = hand.palm_direction(v)
        t = target / target.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        rot = rotations.shortest_arc(d, t)
        sd, _ = signed(v)
        k = max(sd.shape[1] // 20, 1)  # the closest 5 % of the vertices
        near = sd.abs() <= sd.abs().kthvalue(k, dim=1, keepdim=True).values
        pivot = (v * near[..., None]).sum(1) / near.sum(1, keepdim=True).clamp_min(1)
        go2 = rotations.matrix_to_axis_angle(rot @ rotations.axis_angle_to_matrix(go))
        j0 = torch.as_tensor(hand.j0["right"], dtype=go.dtype)
        # MANO poses the root about its rest joint j0: v = R·(x − j0) + j0 + tr, so turning v about the pivot p
        # by Q gives tr' = Q·(j0 + tr − p) + p − j0
        tr2 = ((j0 + tr - pivot)[:, None] @ rot.transpose(1, 2))[:, 0] + pivot - j0
    return go2, tr2
