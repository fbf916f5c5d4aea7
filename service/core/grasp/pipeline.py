"""Grasp generation: CGrasp → MANO → RefineNet (3 iterations) → a short test-time polish, back in the world frame.

Frames. The networks see the object the way CGrasp's inference prepares it (research notes §2.3, §6): centred at its
bounding-box centre, in its world orientation (the object pose's rotation applied, as CWGrasp passes the object's
real rotation), 2048 sampled vertices BPS-encoded. A right hand's network frame is world − origin; a left hand is
solved as the x-mirror of that problem (DESIGN §3): object, direction and the result are mirrored, the right-hand
networks and MANO_RIGHT run unchanged, and the result is converted to real MANO_LEFT parameters (posing the left
model gives the mirrored mesh). The API's approach direction points from the object towards the hand; the network's
condition is its negation (:func:`service.core.nets.cgrasp.direction_condition`).

RefineNet runs as the reference does — the h2o distances recomputed before iterations 2 and 3 — with a kd-tree over
the 2048 object points instead of a dense [B, V, 2048] distance matrix (same values).

Polish (``polish=True``, on by default; held-out figures in ``benchmarks/cgrasp_eval.json`` and the README): four
Adam steps on each grasp's global orientation, translation and finger pose (compiled: :mod:`service.core.grasp.polish`),
against

* penetration — hand vertices more than 0.8 mm inside the object (linear, plus a quadratic term that holds back the
  deepest ones);
* attraction — inner-surface (palmar) vertices that start within 4 cm of the surface are pulled to 0.4 mm inside;
* direction — the palm direction stays on the requested one (for the unconditioned baseline: on its own start);
* prior — finger pose and placement stay close to the network's output;
* receptacle (optional) — hand vertices inside the receptacle's signed distance are pushed out.

The steps are few and large (the learning rate decays over them); translation steps stay small (3 mm), since larger
ones push fingers through thin walls. Then each hand is turned by the smallest rotation that puts its palm exactly on
the requested direction (:func:`align_palm_direction`, about the vertices nearest the surface), and the *snap*
(:mod:`service.core.grasp.snap`) settles palm and fingers by a discrete search scored like the metrics: two coarse
rounds that bring fingers and palm in from up to 10 mm, then three on the metric's ±1 mm band — what a balance of
forces cannot do: it leaves fewer vertices pressed in for the same contact. (Until this version the polish was 36
small Adam steps, a 4-step clean-up and four snap rounds: about the same figures at 2.6–3.3× the polish time.)

The object's signed distance during the polish is point-to-plane against dense surface samples, the nearest sample found
through a voxel grid of precomputed nearest-sample indices (built once per object): differentiable, exact on planes and
fast on one CPU thread. Reported metrics use :meth:`GraspObject.signed_distance`: the sign from
:class:`~service.core.geometry.sdf.MeshSDF`'s inside test (ray parity for watertight meshes, winding numbers otherwise —
the report says which) and the exact distance to the triangles of the nearest surface samples.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TypeVar

import numpy as np
import torch
import trimesh
from pykdtree.kdtree import KDTree

from service.core import metrics as metrics_mod
from service.core import rotations
from service.core.bodies.lean_mano import SkinnedHand
from service.core.bodies.palm import OFFICIAL_PALM_PAIR, palm_direction, palmar_vertices
from service.core.cache import mesh_key, once_per
from service.core.geometry.distance_field import ForbiddenGrid, ReceptacleDistanceField
from service.core.geometry.plane_grid import PlaneGrid
from service.core.geometry.sdf import MeshSDF
from service.core.geometry.triangles import distance_to_triangles
from service.core.grasp.polish import adam_polish
from service.core.grasp.snap import SnapConfig, snap_grasps
from service.core.nets import bps as bps_mod
from service.core.nets.cgrasp import decode_hand_6d, direction_condition

log = logging.getLogger("service.core")
T = TypeVar("T")

NETWORKS = ("cgrasp", "cgrasp_baseline")
CONDITIONED = {"cgrasp": True, "cgrasp_baseline": False}
MIRROR = np.array([-1.0, 1.0, 1.0])
SAMPLE_SPACING_M = 0.0015
METRIC_OUTSIDE_CAP_M = 0.005  # > the contact threshold (1 mm): see grasp_metrics



# ------------------------------------------------------------------------------------------------------------------
# Polish settings
# ------------------------------------------------------------------------------------------------------------------

# the snap's rounds (grasp_snap): two wide ones that reward vertices up to 10 and 4 mm out (bringing fingers and the
# palm onto the surface), then three that settle them on the metrics' ±1 mm band
COARSE_SNAP = (SnapConfig(rounds=1, reward_out_m=0.01, scales=(0.7, 0.85, 1.0, 1.15, 1.3, 1.5),
                          shifts_mm=(-4.0, 0.0, 4.0, 8.0, 12.0)),
               SnapConfig(rounds=1, reward_out_m=0.004, scales=(0.8, 0.9, 1.0, 1.1, 1.25),
                          shifts_mm=(-2.0, 0.0, 2.0, 4.0), reach_m=0.012))
FINE_SNAP = SnapConfig(rounds=3, reach_m=0.012, scales=(0.85, 0.91, 0.96, 1.0, 1.04, 1.09, 1.16), w_deep=0.8,
                       shifts_mm=(-0.5, 0.0, 0.5), normal_mm=(0.5, 1.0))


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
    align_direction: bool = True  # turn each hand so that its palm direction is the requested one, then snap
    coarse: tuple[SnapConfig, ...] = COARSE_SNAP  # wide snap rounds before ``snap``: far fingers and the palm in
    snap: SnapConfig | None = FINE_SNAP  # the discrete settle afterwards (None: off, and no ``coarse`` either)

    def adam_arguments(self) -> dict:
        """The schedule and loss of the Adam steps as :func:`~service.core.grasp.polish.adam_polish` takes them
        (learning rates and prior weights per parameter column: root 3, fingers 45, translation 3)."""
        def per_column(values: tuple[float, float, float]) -> np.ndarray:
            return np.concatenate([np.full(n, v) for n, v in zip((3, 45, 3), values, strict=True)])

        return dict(steps=self.steps, lr=per_column((self.lr_orient, self.lr_pose, self.lr_transl)),
                    prior=per_column((self.w_pose_prior, self.w_pose_prior, self.w_transl_prior)),
                    final_lr_fraction=self.final_lr_fraction, pen_margin=self.pen_margin_m,
                    pen_quadratic=self.pen_quadratic, attract_radius=self.attract_radius_m,
                    attract_target=self.attract_target_m, w_pen=self.w_pen, w_attract=self.w_attract,
                    w_dir=self.w_dir, w_receptacle=self.w_receptacle)


# ------------------------------------------------------------------------------------------------------------------
# The object, prepared once per mesh (cached on the bundle)
# ------------------------------------------------------------------------------------------------------------------

class GraspObject:
    """Object data the generator needs: network-frame points and BPS, surface samples, the inside test."""

    def __init__(self, mesh: trimesh.Trimesh, basis: np.ndarray, *, rotation: np.ndarray | None = None,
                 translation: np.ndarray | None = None, spacing: float = SAMPLE_SPACING_M) -> None:
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
        r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
        local = (v - t) @ r  # world = R·local + t
        c_local = (local.max(0) + local.min(0)) / 2.0
        self.origin = r @ c_local + t  # world position of the network frame's origin
        self.rotation = r
        self.sdf = MeshSDF(v, f)
        self.mesh = self.sdf.mesh  # repaired (orientation) copy in the world frame
        clean = trimesh.Trimesh(local, f, process=False)
        clean.remove_unreferenced_vertices()
        self.bps: dict[str, np.ndarray] = {}
        self.points: dict[str, np.ndarray] = {}
        for side in ("right", "left"):
            mirror = side == "left"
            rot = r if not mirror else rotations.MIRROR_X @ r @ rotations.MIRROR_X
            try:
                prep = bps_mod.prepare_object_points(clean.vertices, clean.faces, rotation=rot, mirror=mirror)
            except (AssertionError, ValueError, FloatingPointError):  # Loop subdivision fails on broken meshes
                prep = bps_mod.prepare_object_points(clean.vertices, clean.faces, rotation=rot, mirror=mirror,
                                                     sampling="surface")
            self.points[side] = prep.points.astype(np.float32)
            self.bps[side] = bps_mod.encode(prep.points, basis).astype(np.float32)
        # pykdtree: the same nearest neighbours as scipy's cKDTree, about twice as fast on these queries
        self._point_trees = {s: KDTree(p, leafsize=16) for s, p in self.points.items()}
        n = int(np.clip(float(self.mesh.area) / spacing ** 2, 4000, 60000))
        samples, face_idx = trimesh.sample.sample_surface(self.mesh, n, seed=0)
        self.samples = np.asarray(samples, dtype=np.float64)
        self.sample_faces = np.asarray(face_idx, dtype=np.int64)
        self.sample_normals = np.asarray(self.mesh.face_normals)[self.sample_faces]
        self._sample_tree = KDTree(self.samples, leafsize=16)
        self._triangles = np.asarray(self.mesh.triangles)

    @property
    def sdf_report(self) -> dict:
        """How signed distances are computed (method, watertight, repairs) for API responses."""
        return self.sdf.report.as_dict()

    # -- frames -------------------------------------------------------------------------------------------------

    def to_net(self, world: np.ndarray, side: str) -> np.ndarray:
        p = np.asarray(world, dtype=np.float64) - self.origin
        return p * MIRROR if side == "left" else p

    def to_world(self, net: np.ndarray, side: str) -> np.ndarray:
        p = np.asarray(net, dtype=np.float64)
        return (p * MIRROR if side == "left" else p) + self.origin

    def samples_net(self, side: str) -> tuple[np.ndarray, np.ndarray, KDTree]:
        """Surface samples, their outward normals and a kd-tree in the network frame of ``side``."""
        def build() -> tuple[np.ndarray, np.ndarray, KDTree]:
            s = self.to_net(self.samples, side)
            n = self.sample_normals * MIRROR if side == "left" else self.sample_normals
            return s, n, KDTree(np.ascontiguousarray(s), leafsize=16)

        return once_per(self, f"samples:{side}", build)

    def plane_distance(self, side: str, resolution: float = 0.0025, band: float = 0.04) -> PlaneGrid:
        """The polish's signed distance of network-frame points (:class:`PlaneGrid`: the tangent plane of the
        surface sample nearest their voxel's centre, ``band`` around the surface), built once per object and side."""
        def build() -> PlaneGrid:
            s, n_s, tree = self.samples_net(side)
            return PlaneGrid.from_samples(s, n_s, resolution, band, tree=tree)

        return once_per(self, f"plane-distance:{side}:{resolution}:{band}", build)

    def point_distance(self, net_points: np.ndarray, side: str) -> np.ndarray:
        """Unsigned distance of network-frame points [..., 3] to the nearest of the 2048 object points (h2o)."""
        p = np.ascontiguousarray(np.asarray(net_points).reshape(-1, 3), dtype=np.float32)
        d, _ = self._point_trees[side].query(p, k=1)
        return d.reshape(np.shape(net_points)[:-1])

    # -- signed distance ----------------------------------------------------------------------------------------

    def unsigned_distance(self, world: np.ndarray, k: int = 4, near: float = 0.005,
                          max_distance: float | None = None) -> np.ndarray:
        """Distance of world points [N, 3] to the surface. Points within ``near`` of a surface sample — where the
        contact and penetration thresholds (±1 mm) lie — get the exact distance to the triangles of their ``k``
        nearest samples (the true distance in practice); farther points the distance to the nearest sample (never
        less than the true distance, and within the sample spacing of it: deep points' depths err on the deep
        side). ``max_distance`` caps the result, and the search for far points stops there (much cheaper)."""
        p = np.ascontiguousarray(np.asarray(world, dtype=np.float64).reshape(-1, 3))
        dk, ic = self._sample_tree.query(p, k=k, distance_upper_bound=near)
        dk, ic = dk.reshape(len(p), k), ic.reshape(len(p), k)
        out = np.empty(len(p))
        close = np.isfinite(dk[:, 0])
        if (~close).any():
            if max_distance is not None and max_distance <= near:  # far points are beyond the cap
                out[~close] = max_distance
            else:  # beyond a cap the query answers inf, capped below
                bound = None if max_distance is None else max_distance
                out[~close], _ = self._sample_tree.query(p[~close], k=1, distance_upper_bound=bound)
        if close.any():
            pc, ic = p[close], ic[close]
            ic = np.where(ic < len(self.samples), ic, ic[:, :1])
            tri = self._triangles[self.sample_faces[ic]]  # [M, k, 3, 3]
            d = distance_to_triangles(np.repeat(pc, k, axis=0), tri.reshape(-1, 3, 3)).reshape(len(pc), k)
            out[close] = d.min(1)
        return out if max_distance is None else np.minimum(out, max_distance)

    def signed_distance(self, world: np.ndarray, max_distance: float | None = None,
                        outside_max: float | None = None) -> np.ndarray:
        """Signed distance (negative inside) of world points [N, 3]; ``max_distance`` caps magnitudes,
        ``outside_max`` only those of outside points (inside depths stay as they are; far outside points cost
        little)."""
        p = np.asarray(world, dtype=np.float64).reshape(-1, 3)
        inside = self.sdf.contains(p)
        if outside_max is None:
            d = self.unsigned_distance(p, max_distance=max_distance)
        else:
            d = np.empty(len(p))
            cap = outside_max if max_distance is None else min(outside_max, max_distance)
            for sel, m in ((inside, max_distance), (~inside, cap)):
                if sel.any():
                    d[sel] = self.unsigned_distance(p[sel], max_distance=m)
        return np.where(inside, -d, d)


def object_key(mesh: trimesh.Trimesh, rotation: np.ndarray | None, translation: np.ndarray | None) -> str:
    """Cache key of a prepared object: mesh content and pose."""
    pose = ["-" if a is None else np.asarray(a, dtype=np.float64).round(9).tobytes().hex()
            for a in (rotation, translation)]
    return mesh_key("grasp-object", mesh, extra=":".join(pose))


# ------------------------------------------------------------------------------------------------------------------
# The hand
# ------------------------------------------------------------------------------------------------------------------

@dataclass
class HandSpec:
    """The right and left MANO models of one asset set and what the generator derives from them."""

    right: torch.nn.Module
    left: torch.nn.Module
    right_id: str
    left_id: str
    faces: dict[str, np.ndarray]  # per side, closed with the wrist cap when the asset has one
    palm_pair: tuple[int, int]  # d = unit(v[b] − v[a]), out of the palm
    inner: np.ndarray  # [V] bool, palmar-side vertices (polish attraction)
    j0: dict[str, np.ndarray]  # rest root joint per side (zero betas)
    skinned: SkinnedHand | None = None  # lean forward of the right model (network frame: refine, polish)

    @property
    def n_vertices(self) -> int:
        return len(self.inner)

    def palm_direction(self, vertices: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """Unit palm directions of this asset's hands [..., V, 3] → [..., 3]."""
        return palm_direction(vertices, self.palm_pair)


def hand_spec(bundle, provenance: str = "standin") -> HandSpec:
    """The :class:`HandSpec` of the ``provenance`` MANO assets (``standin`` or ``official``), built once per bundle."""

    def build() -> HandSpec:
        rid, lid = f"{provenance}-mano-right", f"{provenance}-mano-left"
        right, left = bundle.bodies.get(rid), bundle.bodies.get(lid)
        try:
            ann = bundle.bodies.annotations(rid)["mano"]
            pair = tuple(int(i) for i in ann["palm_direction_vertices"])
            cap = np.asarray(ann.get("wrist_cap_faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
        except Exception:  # official assets carry no annotations: CGrasp's own constants
            pair, cap = OFFICIAL_PALM_PAIR, np.zeros((0, 3), dtype=np.int64)
        with torch.no_grad():
            rr = right(betas=torch.zeros(1, 10))
            rl = left(betas=torch.zeros(1, 10))
        rest_v = rr.vertices[0].double().numpy()
        joints = rr.joints[0, :16].double().numpy()
        faces_r = np.vstack([right.faces, cap]) if len(cap) else right.faces
        faces_l = np.asarray(left.faces, dtype=np.int64)
        if len(cap):
            faces_l = np.vstack([faces_l, cap[:, [0, 2, 1]]])
        lbs = right.model.lbs_weights.detach().double().numpy()
        return HandSpec(right=right, left=left, right_id=rid, left_id=lid, faces={"right": faces_r, "left": faces_l},
                        palm_pair=pair, inner=palmar_vertices(rest_v, right.faces, joints, lbs, pair),
                        j0={"right": joints[0], "left": rl.joints[0, 0].double().numpy()},
                        skinned=SkinnedHand(right.model))

    return bundle.derived.get(f"hand-spec:{provenance}", build)


# ------------------------------------------------------------------------------------------------------------------
# Results
# ------------------------------------------------------------------------------------------------------------------

@dataclass
class GraspSet:
    """N grasps of one object, in the world frame of the request."""

    side: str
    mano: list[dict]  # per grasp: global_orient[3], hand_pose[45], transl[3], betas[10], side, body_model
    vertices: np.ndarray  # [N, V, 3] world
    faces: np.ndarray  # [F, 3] hand faces of this side (wrist closed when the asset allows)
    approach_direction: np.ndarray  # [N, 3] requested (API sense: object → hand)
    palm_direction: np.ndarray  # [N, 3] achieved (out of the palm, towards the object)
    direction_error_deg: np.ndarray  # [N] angle between palm direction and −approach direction
    metrics: list[dict]  # per grasp: contact_ratio, penetration_pct, max_depth_mm, penetration_depth_mm (or None)
    sdf: dict  # how signed distances were computed (method, watertight, repairs)
    network: str
    refined: bool
    polished: bool
    models: dict = field(default_factory=dict)  # network and hand asset ids used
    timing_ms: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------------------------
# Steps
# ------------------------------------------------------------------------------------------------------------------

def _mano(model: torch.nn.Module, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
    return model(global_orient=go, hand_pose=hp, transl=tr, betas=torch.zeros(len(go), 10, dtype=go.dtype)).vertices


def refine_grasps(refinenet, hand: HandSpec, obj: GraspObject, side: str, go: torch.Tensor, hp: torch.Tensor,
           tr: torch.Tensor, n_iters: int = 3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """RefineNet's forward (research notes §1.5) with kd-tree h2o distances: returns refined (go, hp, tr)."""
    n_in = refinenet.bn1.num_features
    if n_in != hand.n_vertices:
        raise ValueError(f"RefineNet expects {n_in} hand vertices, the hand asset has {hand.n_vertices}")
    b = len(go)
    rot = rotations.axis_angle_to_matrix(torch.cat([go, hp], 1).reshape(b, 16, 3))
    pose6d = rotations.matrix_to_cgrasp_6d(rot).reshape(b, 96)
    transl = tr
    with torch.no_grad():
        for i in range(n_iters):
            if i == 0:
                verts = hand.skinned(go, hp, tr)
            else:  # (skinned from the 6D's matrices: no axis-angle round trip)
                verts = hand.skinned.from_rotations(rotations.cgrasp_6d_to_matrix(pose6d.reshape(b, -1, 6)), transl)
            h2o = torch.as_tensor(obj.point_distance(verts.numpy(), side), dtype=verts.dtype)
            # (the network on its device; hand, distances and the rest of the pipeline on the CPU)
            dev = refinenet.bn1.weight.device
            pose6d, transl = (t.cpu() for t in refinenet.step(h2o.to(dev), pose6d.to(dev), transl.to(dev)))
        p = decode_hand_6d(pose6d, transl)
    return p.global_orient, p.hand_pose, p.transl


def polish_grasps(hand: HandSpec, obj: GraspObject, side: str, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor,
           target_dir: torch.Tensor, *, config: PolishConfig = PolishConfig(),
           receptacle_sdf: ReceptacleDistanceField | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Test-time contact/penetration polish in the network frame (see the module docstring) → (go, hp, tr)."""
    c = config
    signed = obj.plane_distance(side)

    forbidden = ForbiddenGrid.of(receptacle_sdf, mirror_x=side == "left", origin=obj.origin)
    go, hp, tr = adam_polish(hand.skinned, hand.palm_pair, hand.inner, signed, go, hp, tr, target_dir,
                             **c.adam_arguments(), forbidden=forbidden)
    target = target_dir / target_dir.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    if c.align_direction:
        go, tr = align_palm_direction(hand, go, hp, tr, target, signed)
    if c.snap is not None:
        for snap in (*c.coarse, c.snap):
            go, hp, tr = snap_grasps(hand.skinned, hand.palm_pair, signed, go, hp, tr, snap, forbidden=forbidden)
    return go, hp, tr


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


def to_world_mano(hand: HandSpec, obj: GraspObject, side: str, go: np.ndarray, hp: np.ndarray,
                  tr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame MANO parameters of the side's model from right-hand network-frame parameters [B, ·].

    Right: the frame differs by a translation only. Left (DESIGN §3): rotations (x, y, z) → (x, −y, −z) and
    transl = M·(J0ʳ + transl) − J0ˡ + origin, so that posing MANO_LEFT gives M·(right vertices) + origin."""
    if side == "right":
        return go, hp, tr + obj.origin
    flip = np.array([1.0, -1.0, -1.0])
    go_l = go * flip
    hp_l = (hp.reshape(-1, 15, 3) * flip).reshape(-1, 45)
    tr_l = (hand.j0["right"] + tr) * MIRROR - hand.j0["left"] + obj.origin
    return go_l, hp_l, tr_l


def grasp_metrics(obj: GraspObject, vertices: np.ndarray, approach: np.ndarray, *,
                  with_depth: bool = False) -> list[dict]:
    """DESIGN §7 per-grasp figures against the object (world frame): contact ratio, penetration %, max depth, and
    (``with_depth``) penetration depth along the approach direction (else None: its sphere tracing is slow)."""
    n, v = vertices.shape[:2]
    # outside distances past the contact threshold change no figure: capped, their search is cut short
    sd = obj.signed_distance(vertices.reshape(-1, 3), outside_max=METRIC_OUTSIDE_CAP_M).reshape(n, v)
    out = []
    for i in range(n):
        if not with_depth:
            depth = None
        elif (sd[i] < 0).any():
            depth = float(metrics_mod.penetration_depth_mm(vertices[i], approach[i], obj))
        else:
            depth = 0.0
        out.append({"contact_ratio": metrics_mod.contact_ratio(sd[i]),
                    "penetration_pct": metrics_mod.penetration_percentage(sd[i]),
                    "max_depth_mm": metrics_mod.max_penetration_depth_mm(sd[i]),
                    "penetration_depth_mm": depth})
    return out


# ------------------------------------------------------------------------------------------------------------------
# The entry point
# ------------------------------------------------------------------------------------------------------------------

def warm_up(bundle) -> float | None:
    """Compile the polish's kernels, or load them from numba's cache (``service/core/__pycache__``), so that the
    first request does not wait for them: about 20 s on a fresh checkout, 0.4 s after. Returns the seconds, or None
    (logged) when it failed: then only the first grasp pays for it (missing hand assets are reported there)."""
    try:
        return _warm_up(bundle)
    except Exception:
        log.exception("warming the grasp kernels failed")
        return None


def _warm_up(bundle) -> float:
    t0 = time.perf_counter()
    spec = hand_spec(bundle)
    go, hp, tr = torch.zeros(1, 3), torch.zeros(1, 45), torch.zeros(1, 3)
    target = spec.palm_direction(spec.skinned(go, hp, tr))
    surface = PlaneGrid.half_space(-target[0].numpy(), 1.0)  # a plane far from the hand
    c = PolishConfig(steps=1)
    snap_grasps(spec.skinned, spec.palm_pair, surface, go, hp, tr, replace(c.snap, rounds=1))
    adam_polish(spec.skinned, spec.palm_pair, spec.inner, surface, go, hp, tr, target, **c.adam_arguments())
    seconds = time.perf_counter() - t0
    log.info("grasp kernels ready in %.1f s", seconds)
    return seconds


def prepare_object(bundle, object_mesh: trimesh.Trimesh, object_pose: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> tuple[GraspObject, bool]:
    """The cached :class:`GraspObject` of a world-frame mesh (and its pose, if the mesh came posed); → (obj, hit)."""
    r, t = (None, None) if object_pose is None else object_pose
    return bundle.derived.get_or_build(object_key(object_mesh, r, t), lambda: GraspObject(
        object_mesh, bundle_basis(bundle), rotation=r, translation=t))


def bundle_basis(bundle) -> np.ndarray:
    """The BPS basis the networks were trained with: ours, or the official ``bps.npz`` beside official networks."""

    def build():
        if bundle.model_dir is not None:
            from pathlib import Path

            p = Path(bundle.model_dir) / "bps.npz"
            if p.is_file() and (Path(bundle.model_dir) / "cgrasp.pt").is_file():
                return bps_mod.load_basis(p)
        return bps_mod.load_basis()

    return bundle.derived.get("bps-basis", build)


def generate_grasps(bundle, object_mesh: trimesh.Trimesh, approach_directions: np.ndarray, hand: str = "right", *,
                    seed: int = 0, refine: bool = True, polish: bool = True, network: str = "cgrasp",
                    receptacle_sdf: ReceptacleDistanceField | None = None,
                    object_pose: tuple[np.ndarray, np.ndarray] | None = None, with_metrics: bool = True,
                    depth_along_approach: bool = False, polish_config: PolishConfig | None = None) -> GraspSet:
    """N grasps of ``object_mesh`` (world frame), one per approach direction [N, 3] (unit, object → hand).

    ``object_pose`` (R, t) says the mesh was posed as world = R·v + t, so the network frame is centred at the
    posed local bounding-box centre as CGrasp does it; without it the world bounding box is used. ``seed`` fixes the
    latents. ``network``: ``cgrasp`` (direction-conditioned) or ``cgrasp_baseline`` (the same architecture trained
    without the direction; its condition is zero). ``receptacle_sdf`` (torch world points → signed distance) adds a
    receptacle-penetration term to the polish. ``with_metrics`` adds the DESIGN §7 per-grasp metrics;
    ``depth_along_approach`` adds their slow penetration depth along the approach (else None).
    Raises :class:`~service.core.errors.ModelUnavailable` when a
    checkpoint is missing and ``ValueError`` for bad arguments.
    """
    if hand not in ("right", "left"):
        raise ValueError("hand must be 'right' or 'left'")
    if network not in NETWORKS:
        raise ValueError(f"network must be one of {NETWORKS}")
    a = np.asarray(approach_directions, dtype=np.float64).reshape(-1, 3)
    norms = np.linalg.norm(a, axis=1, keepdims=True)
    if len(a) == 0 or not np.isfinite(a).all() or np.any(norms < 1e-9):
        raise ValueError("approach_directions must be finite, non-zero [N, 3] vectors")
    a = a / norms
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    net = bundle.network(network)
    rnet = bundle.network("refinenet") if refine else None
    from service.core.bundle import network_path

    provenance = network_path(network, bundle.model_dir, bundle.checkpoint_dir)[1]
    spec = hand_spec(bundle, provenance)
    obj, hit = prepare_object(bundle, object_mesh, object_pose)
    t1 = time.perf_counter()
    timing["prepare"] = (t1 - t0) * 1000.0
    timing["object_cache"] = 1.0 if hit else 0.0

    n = len(a)
    dtype = torch.float32
    bps_t = torch.as_tensor(obj.bps[hand], dtype=dtype)[None].expand(n, -1)
    a_net = torch.as_tensor(a, dtype=dtype)  # network-frame orientation = world orientation (mirrored for left)
    cond = direction_condition(a_net, hand) if CONDITIONED[network] else torch.zeros(n, 3, dtype=dtype)
    gen = torch.Generator().manual_seed(int(seed))  # (latents drawn on the CPU: the same on any device)
    dev = net.dec_bn1.weight.device
    # the decoder's products with this object's BPS (most of its weights), computed once per object
    terms = once_per(obj, f"decoder-terms:{provenance}:{network}:{hand}",
                       lambda: net.object_terms(torch.as_tensor(obj.bps[hand], dtype=dtype, device=dev)))
    out = net.sample(bps_t.to(dev), cond.to(dev), generator=gen, terms=terms)
    go, hp, tr = out["global_orient"].cpu(), out["hand_pose"].cpu(), out["transl"].cpu()
    t2 = time.perf_counter()
    timing["cgrasp"] = (t2 - t1) * 1000.0
    if rnet is not None:
        go, hp, tr = refine_grasps(rnet, spec, obj, hand, go, hp, tr)
    t3 = time.perf_counter()
    timing["refinenet"] = (t3 - t2) * 1000.0
    if polish:
        if CONDITIONED[network]:
            target = direction_condition(a_net, hand)
        else:
            with torch.no_grad():
                target = spec.palm_direction(spec.skinned(go, hp, tr))
        go, hp, tr = polish_grasps(spec, obj, hand, go, hp, tr, target, receptacle_sdf=receptacle_sdf,
                                         config=polish_config or PolishConfig())
    t4 = time.perf_counter()
    timing["polish"] = (t4 - t3) * 1000.0

    gw, hw, tw = to_world_mano(spec, obj, hand, go.double().numpy(), hp.double().numpy(), tr.double().numpy())
    with torch.no_grad():
        if hand == "right":  # the lean forward of MANO_RIGHT, in the network frame (world − origin)
            verts = spec.skinned(go, hp, tr).double().numpy() + obj.origin
        else:
            verts = _mano(spec.left, torch.as_tensor(gw, dtype=dtype), torch.as_tensor(hw, dtype=dtype),
                          torch.as_tensor(tw, dtype=dtype)).double().numpy()
    palm = spec.palm_direction(verts)
    err = metrics_mod.direction_error_deg(-a, palm)
    err = np.atleast_1d(np.asarray(err, dtype=np.float64))
    t5 = time.perf_counter()
    timing["mano"] = (t5 - t4) * 1000.0
    mets = grasp_metrics(obj, verts, a, with_depth=depth_along_approach) if with_metrics else [{} for _ in range(n)]
    timing["metrics"] = (time.perf_counter() - t5) * 1000.0
    body_model = spec.right_id if hand == "right" else spec.left_id
    mano = [{"global_orient": gw[i].tolist(), "hand_pose": hw[i].tolist(), "transl": tw[i].tolist(),
             "betas": [0.0] * 10, "side": hand, "body_model": body_model} for i in range(n)]
    timing["total"] = (time.perf_counter() - t0) * 1000.0
    return GraspSet(side=hand, mano=mano, vertices=verts, faces=spec.faces[hand], approach_direction=a,
                    palm_direction=palm, direction_error_deg=err, metrics=mets, sdf=obj.sdf_report, network=network,
                    refined=rnet is not None, polished=polish,
                    models={"network": f"{provenance}-{network.replace('_', '-')}",
                            "refinenet": f"{provenance}-refinenet" if rnet is not None else None,
                            "hand": body_model}, timing_ms=timing)
