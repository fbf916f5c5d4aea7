"""Optimisation-based synthesis of right-hand MANO grasps on procedural objects (training data for CGrasp).

Recipe (DESIGN §10), batched in torch on the CPU, one object at a time:

1. **Pre-shape and placement.** Each candidate starts from one of four canonical hand shapes (power wrap,
   precision pinch, tripod, lateral; :data:`SHAPES`), jittered. A random surface point and its normal tilted by
   about 20° give the approach direction ``u`` (unit, from the object towards the hand: the API's sense); a ray
   along −u from outside gives the target point. The hand is turned so that its palm direction (annotated vertex
   pair) is −u, with a roll about u chosen so that the object's span between thumb and fingers fits the shape's
   aperture (candidates where no roll fits are dropped), and slid along u until its palm or knuckles first touch
   the object (GraspIt's approach); pinch shapes stop with their fingertips around the part to hold.
2. **Closing.** Every finger joint closes in small steps towards the shape's closed pose; a link that touches the
   object stops, with the joints proximal to it (GraspIt's auto-grasp), the distal ones go on.
3. **Refinement.** Adam on global orientation, translation and the finger parameters: contact attraction of each
   active finger's inner (palmar) surface and of the palm's, weaker attraction of all inner vertices near the
   surface, a penetration penalty from the object's signed distance, thumb opposition (the thumb's contact normal
   against the fingers'), finger–finger collision spheres, and a prior towards the pre-shape. Joint limits are hard:
   the finger parameters live in a box (:class:`FingerModel`) and are projected back after each step. Then the
   fingers close once more from there (links that touch stay), and a short relaxation opens any link, or backs
   off a palm, that still sinks in by more than 0.7 mm (by the grid).
4. **Acceptance**, re-checked on the exact signed distance (:class:`service.core.geometry.sdf.MeshSDF`, on the vertices
   and the face centroids): max penetration ≤ 2 mm, the thumb and at least two other fingers in contact
   (a vertex of the finger within 1 mm of the surface, DESIGN §7's contact threshold), and force closure
   (friction 0.5, :func:`force_closure`) on one contact per touching link.

Speed: the signed distance used during optimisation is a grid around the object, sampled trilinearly
(:class:`SDFGrid`), unsigned distance from a kd-tree of dense surface samples (point-to-plane near the surface),
sign from Embree ray parity; the exact one is only evaluated on finished candidates.

Finger pose: 20 parameters (per long finger: MCP flexion and spread, PIP and DIP flexion; thumb: CMC flexion and
opposition, MCP and IP flexion) mapped linearly to the 45 MANO axis-angle numbers, with axes computed from the hand
model's own rest joints, so the same code serves the stand-in and the licensed MANO.

Frames: objects are the procedural meshes (bbox centre at the origin, z-up); each accepted grasp is then turned
with its object by a random rotation about z (objects stay upright) and the record holds that pose
(world = R·v + t). Hands are right hands; :func:`mirror_grasp` gives the left-hand parameters of the mirrored scene
(DESIGN §3), which pose MANO_LEFT into the mirrored mesh.
"""

from __future__ import annotations

import json
import math
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from scipy.spatial import ConvexHull, QhullError, cKDTree

from service.core.bodies.palm import palm_direction, palmar_vertices
from service.core.checksums import sha256_file
from service.core.geometry.sdf import MeshSDF
from service.core.geometry.triangles import closest_points

FINGERS = ("index", "middle", "pinky", "ring", "thumb")  # MANO order
FINGER_JOINTS = {"index": (1, 2, 3), "middle": (4, 5, 6), "pinky": (7, 8, 9), "ring": (10, 11, 12),
                 "thumb": (13, 14, 15)}
LONG_FINGERS = ("index", "middle", "ring", "pinky")

MAX_PENETRATION_M = 0.002
CONTACT_M = 0.001
FRICTION = 0.5
FC_MIN_EPSILON = 1e-3
HAND_ASSET = "standin-mano-right"

# parameter layout: 4 per long finger (mcp flex, mcp spread, pip flex, dip flex), then 4 for the thumb
# (cmc flex, cmc opposition, mcp flex, ip flex)
PARAM_NAMES = tuple([f"{f}_{k}" for f in LONG_FINGERS for k in ("mcp", "spread", "pip", "dip")]
                    + ["thumb_cmc", "thumb_opp", "thumb_mcp", "thumb_ip"])
N_PARAMS = len(PARAM_NAMES)
_LONG_LIMITS = {"mcp": (-0.25, 1.6), "spread": (-0.3, 0.3), "pip": (0.0, 1.9), "dip": (0.0, 1.3)}
_THUMB_LIMITS = {"thumb_cmc": (-0.5, 0.6), "thumb_opp": (-0.3, 1.4), "thumb_mcp": (-0.4, 0.8),
                 "thumb_ip": (-0.3, 1.2)}


def _limits() -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [], []
    for name in PARAM_NAMES:
        a, b = _THUMB_LIMITS[name] if name.startswith("thumb") else _LONG_LIMITS[name.split("_")[1]]
        lo.append(a)
        hi.append(b)
    return np.array(lo), np.array(hi)


PARAM_LO, PARAM_HI = _limits()


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


# ------------------------------------------------------------------------------------------------------------------
# Canonical shapes
# ------------------------------------------------------------------------------------------------------------------

def _shape(fingers: dict[str, tuple[float, float, float, float]]) -> np.ndarray:
    p = np.zeros(N_PARAMS)
    for f, vals in fingers.items():
        base = LONG_FINGERS.index(f) * 4 if f != "thumb" else 16
        p[base:base + 4] = vals
    return p


@dataclass(frozen=True)
class CanonicalShape:
    """A grasp type: open pre-shape, closed target, the fingers that must reach the object, the spot (in the
    hand) the object is aimed at ("palm" or "pinch": between thumb tip and index tip) and its stand-off."""

    name: str
    open: np.ndarray
    closed: np.ndarray
    active: tuple[str, ...]
    centre: str
    palm_contact: bool


SHAPES: tuple[CanonicalShape, ...] = (
    CanonicalShape(
        "power",
        _shape({f: (0.15, 0.0, 0.15, 0.1) for f in LONG_FINGERS} | {"thumb": (-0.4, 0.4, -0.2, 0.0)}),
        _shape({f: (1.5, 0.0, 1.8, 1.2) for f in LONG_FINGERS} | {"thumb": (0.2, 1.3, 0.5, 0.9)}),
        ("thumb", "index", "middle", "ring", "pinky"), "palm", True),
    CanonicalShape(
        "pinch",
        _shape({"index": (0.3, 0.05, 0.25, 0.1), "middle": (0.3, -0.05, 0.25, 0.1),
                "ring": (0.9, 0.0, 1.3, 0.9), "pinky": (1.0, 0.0, 1.4, 1.0), "thumb": (-0.3, 1.0, -0.2, 0.0)}),
        _shape({"index": (1.1, 0.05, 0.9, 0.4), "middle": (1.1, -0.05, 0.9, 0.4),
                "ring": (1.2, 0.0, 1.5, 1.0), "pinky": (1.3, 0.0, 1.5, 1.0), "thumb": (-0.1, 1.3, 0.3, 0.6)}),
        ("thumb", "index", "middle"), "pinch", False),
    CanonicalShape(
        "tripod",
        _shape({"index": (0.35, 0.15, 0.35, 0.2), "middle": (0.4, -0.1, 0.4, 0.2),
                "ring": (0.6, -0.2, 0.7, 0.4), "pinky": (0.7, -0.25, 0.8, 0.5), "thumb": (-0.3, 1.1, -0.2, 0.0)}),
        _shape({"index": (1.2, 0.15, 1.2, 0.8), "middle": (1.2, -0.1, 1.2, 0.8),
                "ring": (1.3, -0.2, 1.4, 0.9), "pinky": (1.4, -0.25, 1.4, 0.9), "thumb": (0.0, 1.3, 0.3, 0.7)}),
        ("thumb", "index", "middle"), "pinch", False),
    CanonicalShape(
        "lateral",
        _shape({"index": (0.5, 0.0, 0.8, 0.4), "middle": (0.6, 0.0, 0.9, 0.5), "ring": (0.7, 0.0, 1.0, 0.6),
                "pinky": (0.8, 0.0, 1.1, 0.7), "thumb": (-0.4, 0.2, -0.2, 0.0)}),
        _shape({"index": (1.3, 0.0, 1.6, 1.0), "middle": (1.4, 0.0, 1.7, 1.1), "ring": (1.5, 0.0, 1.8, 1.1),
                "pinky": (1.5, 0.0, 1.8, 1.1), "thumb": (0.4, 0.7, 0.6, 0.8)}),
        ("thumb", "index", "middle"), "palm", False),
)
SHAPE_NAMES = tuple(s.name for s in SHAPES)
APERTURE = {"power": 0.09, "pinch": 0.07, "tripod": 0.07, "lateral": 0.05}  # widest object span (m) between
# the thumb and the fingers that each shape can close on


# ------------------------------------------------------------------------------------------------------------------
# The hand
# ------------------------------------------------------------------------------------------------------------------

class FingerModel:
    """Finger parameters [B, 20] → MANO hand pose [B, 45] (axis-angle), linear, axes from the rest joints.

    Long fingers flex about (bone direction × palm normal), towards the palm, and spread about the palm normal; the
    thumb's joints flex about (bone direction × direction to the palm centre) and its CMC also turns about the
    hand's long axis, under the palm (opposition)."""

    def __init__(self, rest_joints: np.ndarray, palm_normal: np.ndarray):
        j = np.asarray(rest_joints, dtype=np.float64)[:16]
        n = _unit(np.asarray(palm_normal, dtype=np.float64))
        a = np.zeros((45, N_PARAMS))

        def put(joint: int, param: int, axis: np.ndarray) -> None:
            a[(joint - 1) * 3:(joint - 1) * 3 + 3, param] = _unit(axis)

        def bone(joint: int, k: int, ids: tuple[int, int, int]) -> np.ndarray:
            child = j[ids[k + 1]] if k < 2 else j[joint] + (j[joint] - j[ids[k - 1]])
            return _unit(child - j[joint])

        for fi, f in enumerate(LONG_FINGERS):
            ids = FINGER_JOINTS[f]
            for k, joint in enumerate(ids):
                d = bone(joint, k, ids)
                col = fi * 4 + (0 if k == 0 else k + 1)
                put(joint, col, np.cross(d, n))
            put(ids[0], fi * 4 + 1, n)
        ids = FINGER_JOINTS["thumb"]
        centre = j[[0, 1, 4, 7, 10]].mean(0) + 0.025 * n
        hand_axis = _unit(j[4] - j[0])
        for k, joint in enumerate(ids):
            d = bone(joint, k, ids)
            q = centre - j[joint]
            q = q - (q @ d) * d
            put(joint, 16 + (0 if k == 0 else k + 1), np.cross(d, q))
        d13 = bone(13, 0, ids)
        opp = hand_axis if (np.cross(hand_axis, d13) @ n) > 0 else -hand_axis  # turns the thumb palm-wards
        put(13, 17, opp)
        self.matrix = torch.as_tensor(a, dtype=torch.float32)  # [45, P]
        self.lo = torch.as_tensor(PARAM_LO, dtype=torch.float32)
        self.hi = torch.as_tensor(PARAM_HI, dtype=torch.float32)

    def pose(self, params: torch.Tensor) -> torch.Tensor:
        return params @ self.matrix.T

    def clamp(self, params: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(params, self.hi), self.lo)


class HandKit:
    """The right MANO hand and what the synthesiser derives from it once: vertex groups per link and finger,
    inner (palmar) vertices, fingertips, the palm-direction pair, the 99 interaction vertices."""

    def __init__(self, hand=None, annotations: dict | None = None):
        if hand is None or annotations is None:
            from service.core.bodies.registry import BodyModels

            bm = BodyModels()
            hand = hand if hand is not None else bm.get(HAND_ASSET)
            annotations = annotations if annotations is not None else bm.annotations(HAND_ASSET)
        self.hand = hand
        self.faces = np.asarray(hand.faces, dtype=np.int64)
        ann = annotations["mano"]
        self.palm_pair = tuple(int(i) for i in ann["palm_direction_vertices"])
        self.interaction_ids = np.asarray(ann["interaction_vertices"], dtype=np.int64)
        self.fingertips = {k: int(v) for k, v in ann["fingertips"].items()}
        with torch.no_grad():
            rest = hand(betas=torch.zeros(1, 10))
        self.rest_vertices = rest.vertices[0].double().numpy()
        self.rest_joints = rest.joints[0, :16].double().numpy()
        self.palm_normal = palm_direction(self.rest_vertices, self.palm_pair)
        self.fingers = FingerModel(self.rest_joints, self.palm_normal)
        w = hand.model.lbs_weights.detach().numpy()
        self.link = w.argmax(1)  # the joint (0..15) each vertex follows most
        self.finger_of_vertex = np.full(len(self.link), -1)
        for fi, f in enumerate(FINGERS):
            self.finger_of_vertex[np.isin(self.link, FINGER_JOINTS[f])] = fi
        normals = trimesh.Trimesh(self.rest_vertices, self.faces, process=False).vertex_normals
        self.rest_normals = np.asarray(normals)
        self.inner = inner = palmar_vertices(self.rest_vertices, self.faces, self.rest_joints, w, self.palm_pair)
        # contact regions per finger: inner vertices of the middle and distal links (thumb: all three)
        self.finger_regions = []
        for f in FINGERS:
            ids = FINGER_JOINTS[f]
            links = ids if f == "thumb" else ids[1:]
            self.finger_regions.append(np.nonzero(inner & np.isin(self.link, links))[0])
        self.palm_region = np.nonzero(inner & (self.link == 0))[0]
        # collision spheres: points along each finger's bones (joint, midpoints, tip)
        self.tip_ids = np.array([self.fingertips[f] for f in FINGERS])

    def forward(self, global_orient: torch.Tensor, transl: torch.Tensor, params: torch.Tensor):
        """Vertices [B,V,3] and joints [B,16,3] of right hands with finger parameters ``params``."""
        out = self.hand(global_orient=global_orient, hand_pose=self.fingers.pose(params), transl=transl)
        return out.vertices, out.joints[:, :16]

    def palm_direction(self, vertices: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        return palm_direction(vertices, self.palm_pair)


# ------------------------------------------------------------------------------------------------------------------
# The object: signed-distance grid, surface samples, exact SDF
# ------------------------------------------------------------------------------------------------------------------

class SDFGrid:
    """Signed distance (negative inside) and outward normals on a regular grid around a watertight mesh, sampled
    trilinearly in torch (differentiable in the query points). Outside the grid: the border value plus the
    distance to the grid box."""

    def __init__(self, mesh: trimesh.Trimesh, margin: float = 0.04, max_cells: int = 60, min_voxel: float = 0.002,
                 n_samples: int = 80_000, seed: int = 0):
        lo, hi = mesh.bounds[0] - margin, mesh.bounds[1] + margin
        voxel = max(min_voxel, float((hi - lo).max()) / max_cells)
        shape = np.ceil((hi - lo) / voxel).astype(int) + 1
        hi = lo + (shape - 1) * voxel
        self.lo, self.hi, self.voxel, self.shape = lo, hi, voxel, tuple(int(s) for s in shape)
        self.surface = SurfaceSamples(mesh, n_samples, seed)
        axes = [lo[i] + voxel * np.arange(shape[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        dist, _, _ = self.surface.nearest(pts)
        inside = np.asarray(mesh.ray.contains_points(pts), dtype=bool)
        sdf = np.where(inside, -dist, dist).reshape(shape)
        g = np.stack(np.gradient(sdf, voxel), -1)
        g /= np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-9)
        # grid_sample wants [N, C, D, H, W] with (x, y, z) ↔ (W, H, D): store as [z, y, x]
        self._sdf = torch.as_tensor(sdf.transpose(2, 1, 0).copy(), dtype=torch.float32)[None, None]
        self._normal = torch.as_tensor(g.transpose(3, 2, 1, 0).copy(), dtype=torch.float32)[None]
        self._lo = torch.as_tensor(lo, dtype=torch.float32)
        self._hi = torch.as_tensor(hi, dtype=torch.float32)

    def _coords(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pc = torch.maximum(torch.minimum(p, self._hi), self._lo)
        outside = (p - pc).norm(dim=-1)
        g = 2 * (pc - self._lo) / (self._hi - self._lo) - 1
        return g.reshape(1, 1, 1, -1, 3), outside

    def __call__(self, p: torch.Tensor) -> torch.Tensor:
        """Signed distance at points [..., 3] → [...]."""
        g, outside = self._coords(p.reshape(-1, 3))
        d = F.grid_sample(self._sdf, g, mode="bilinear", padding_mode="border", align_corners=True)
        return (d.reshape(-1) + outside).reshape(p.shape[:-1])

    def normal(self, p: torch.Tensor) -> torch.Tensor:
        """Outward unit normal (normalised SDF gradient) at points [..., 3] → [..., 3]."""
        g, _ = self._coords(p.reshape(-1, 3))
        n = F.grid_sample(self._normal, g, mode="bilinear", padding_mode="border", align_corners=True)
        n = n.reshape(3, -1).T
        return (n / n.norm(dim=-1, keepdim=True).clamp_min(1e-9)).reshape(p.shape)


class SurfaceSamples:
    """Dense area-weighted surface samples with their face normals; nearest surface point by kd-tree, refined
    point-to-plane near the surface (exact on flat faces, within the sample spacing elsewhere)."""

    def __init__(self, mesh: trimesh.Trimesh, n: int, seed: int = 0):
        pts, fid = trimesh.sample.sample_surface(mesh, n, seed=seed)
        self.points = np.concatenate([np.asarray(mesh.vertices), pts])
        vn = np.asarray(mesh.vertex_normals)
        self.normals = np.concatenate([vn, np.asarray(mesh.face_normals)[fid]])
        self.spacing = math.sqrt(float(mesh.area) / n)
        self.tree = cKDTree(self.points)

    def nearest(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unsigned distance [N], nearest surface point [N,3] and its outward normal [N,3]."""
        d, i = self.tree.query(p, k=1, workers=1)
        s, n = self.points[i], self.normals[i]
        off = p - s
        along = (off * n).sum(1)
        q = p - along[:, None] * n  # foot point on the sample's tangent plane
        near = np.linalg.norm(q - s, axis=1) < self.spacing
        dist = np.where(near, np.abs(along), d)
        foot = np.where(near[:, None], q, s)
        return dist, foot, n


class MeshNormals:
    """Closest points on a mesh and smooth (Phong) normals there, interpolated from the area-weighted vertex
    normals: deterministic, and the bisector at a sharp edge (a contact's normal at an edge is otherwise whichever
    face happens to be nearest). Candidate faces come from a kd-tree of face centroids."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.tris = np.asarray(mesh.triangles, dtype=np.float64)
        self.vn = np.asarray(mesh.vertex_normals, dtype=np.float64)[np.asarray(mesh.faces)]  # [F,3,3]
        self.tree = cKDTree(self.tris.mean(1))
        self.k = min(16, len(self.tris))

    def closest(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points [N,3] (among the ``k`` faces with the nearest centroids) and their normals."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        _, fi = self.tree.query(p, k=self.k, workers=1)
        fi = fi.reshape(len(p), -1)
        t = self.tris[fi]  # [N,k,3,3]
        q, bary = (x.numpy() for x in closest_points(torch.as_tensor(p[:, None]), torch.as_tensor(t)))
        d = np.linalg.norm(q - p[:, None], axis=-1)
        j = d.argmin(1)
        rows = np.arange(len(p))
        n = (bary[rows, j][..., None] * self.vn[fi[rows, j]]).sum(1)
        return q[rows, j], _unit(n)


# ------------------------------------------------------------------------------------------------------------------
# Force closure
# ------------------------------------------------------------------------------------------------------------------

def force_closure(points: np.ndarray, normals: np.ndarray, friction: float = FRICTION, n_edges: int = 8,
                  min_epsilon: float = FC_MIN_EPSILON) -> tuple[bool, float]:
    """Force-closure test of point contacts with Coulomb friction on a rigid object.

    ``points`` [N,3] on the surface, ``normals`` [N,3] the object's outward normals there. Each friction cone
    (half-angle atan(friction)) is linearised by ``n_edges`` unit forces pushing into the object; the wrenches
    (force, torque about the contacts' centroid divided by their largest distance from it) span 6D. The grasp is
    force-closure iff the origin lies strictly inside their convex hull; the returned quality is the radius of the
    largest origin-centred ball in the hull (Ferrari–Canny ε), ≤ 0 when not closed. Closed means ε ≥ min_epsilon."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = _unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    if len(p) < 2:
        return False, 0.0
    inward = -n
    helper = np.where(np.abs(inward[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = _unit(np.cross(inward, helper))
    t2 = np.cross(inward, t1)
    ang = 2 * np.pi * np.arange(n_edges) / n_edges
    f = (inward[:, None] + friction * (np.cos(ang)[None, :, None] * t1[:, None] + np.sin(ang)[None, :, None]
                                      * t2[:, None]))
    f /= np.linalg.norm(f, axis=-1, keepdims=True)
    c = p.mean(0)
    rho = max(float(np.linalg.norm(p - c, axis=1).max()), 1e-6)
    tau = np.cross((p - c)[:, None], f) / rho
    w = np.concatenate([f, tau], -1).reshape(-1, 6)
    try:
        hull = ConvexHull(w)
    except (QhullError, ValueError):
        return False, 0.0  # wrenches not full-dimensional: some direction can never be resisted
    offsets = hull.equations[:, -1]  # normal·x + offset ≤ 0 inside; unit normals
    eps = float(-offsets.max())
    return eps >= min_epsilon, eps


# ------------------------------------------------------------------------------------------------------------------
# Synthesis
# ------------------------------------------------------------------------------------------------------------------

@dataclass
class SynthConfig:
    candidates: int = 48  # hands optimised together per round
    max_rounds: int = 4  # rounds per object at most (stops early once ``per_object`` are accepted)
    iterations: int = 70
    relax_steps: int = 8
    close_steps: int = 24
    lr_orient: float = 0.02
    lr_transl: float = 0.003
    lr_params: float = 0.04
    w_pen: float = 3e4
    w_contact: float = 3e3
    w_inner: float = 30.0
    w_opposition: float = 1.0
    w_balance: float = 1.0
    w_self: float = 3e3
    w_prior: float = 0.05
    grid_cells: int = 60
    max_penetration: float = MAX_PENETRATION_M
    contact: float = CONTACT_M
    friction: float = FRICTION
    shape_weights: tuple[float, ...] = (0.4, 0.2, 0.2, 0.2)
    rotate_yaw: bool = True


@dataclass
class GraspRecord:
    """One accepted grasp (right hand), in the frame of the object posed by (object_rotation, object_translation)."""

    global_orient: np.ndarray
    hand_pose: np.ndarray
    transl: np.ndarray
    betas: np.ndarray
    palm_direction: np.ndarray
    approach_direction: np.ndarray
    interaction: np.ndarray  # [99,3] hand vertex − nearest object surface point
    object_rotation: np.ndarray
    object_translation: np.ndarray
    shape: int
    max_penetration_m: float
    contact_fingers: np.ndarray  # [5] bool in FINGERS order
    contact_ratio: float
    fc_epsilon: float


@dataclass
class ObjectResult:
    grasps: list[GraspRecord]
    candidates: int
    rejected: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def _rotation_aligning(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation matrices [B,3,3] taking unit vectors a [3] to b [B,3]."""
    v = np.cross(a[None], b)
    c = b @ a
    out = np.empty((len(b), 3, 3))
    for i in range(len(b)):
        if c[i] < -1 + 1e-9:
            axis = _unit(np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0]))
            out[i] = 2 * np.outer(axis, axis) - np.eye(3)
            continue
        k = np.array([[0, -v[i, 2], v[i, 1]], [v[i, 2], 0, -v[i, 0]], [-v[i, 1], v[i, 0], 0]])
        out[i] = np.eye(3) + k + k @ k / (1 + c[i])
    return out


def _axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations [B,3,3] about unit axes [B,3] by angles [B]."""
    k = np.zeros((len(axis), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(0, 2, 1)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3)[None] + s * k + (1 - c) * k @ k


def _matrix_to_aa(r: np.ndarray) -> np.ndarray:
    from service.core.rotations import matrix_to_axis_angle

    return matrix_to_axis_angle(torch.as_tensor(r, dtype=torch.float64)).numpy()


def _aa_to_matrix(aa: np.ndarray) -> np.ndarray:
    from service.core.rotations import axis_angle_to_matrix

    return axis_angle_to_matrix(torch.as_tensor(aa, dtype=torch.float64)).numpy()


class GraspSynthesizer:
    """Synthesises and checks grasps for one object at a time (see the module docstring)."""

    def __init__(self, kit: HandKit | None = None, config: SynthConfig | None = None):
        self.kit = kit or HandKit()
        self.cfg = config or SynthConfig()
        k = self.kit
        self._regions = [torch.as_tensor(r) for r in k.finger_regions]
        self._palm = torch.as_tensor(k.palm_region)
        self._inner = torch.as_tensor(np.nonzero(k.inner)[0])

    # -- placement ------------------------------------------------------------------------------------------------

    def _targets(self, mesh: trimesh.Trimesh, surface: SurfaceSamples, n: int, rng: np.random.Generator):
        """Approach directions u [n,3] and target points [n,3]: a random surface sample, u its normal tilted by
        about 20° at random; the target is where a ray along −u from outside first meets the object (so a
        hidden point, inside a bowl say, gives way to the surface in front of it)."""
        i = rng.integers(len(surface.points), size=n)
        u = _unit(surface.normals[i] + 0.35 * rng.normal(size=(n, 3)))
        radius = float(np.linalg.norm(mesh.extents)) + 0.05
        origin = surface.points[i] + radius * u
        locs, ray_ids, _ = mesh.ray.intersects_location(origin, -u, multiple_hits=False)
        hit = np.full((n, 3), np.nan)
        hit[ray_ids] = locs
        ok = np.nonzero(~np.isnan(hit[:, 0]))[0]
        return u[ok], hit[ok]

    def _choose_roll(self, mesh: trimesh.Trimesh, target: np.ndarray, u: np.ndarray, w: np.ndarray,
                     shape_ids: np.ndarray, rng: np.random.Generator, n_rolls: int = 12) -> np.ndarray:
        """Per candidate, a roll angle about u such that the object fits between the thumb and the fingers.

        The part to hold is centred at c, up to 2 cm below the target point along −u (half the object's thickness
        there when thinner); for each roll, rays along ±w (the rolled opposition axis) from outside towards c
        measure the object's span on that line, which must fit the shape's aperture. Random among the rolls that
        fit; the narrowest otherwise."""
        n = len(u)
        radius = float(np.linalg.norm(mesh.extents)) + 0.05
        start = target - 1e-4 * u
        locs, rid, _ = mesh.ray.intersects_location(start, -u, multiple_hits=False)
        thick = np.full(n, 0.04)
        thick[rid] = np.linalg.norm(locs - start[rid], axis=1)
        self._depth_c = np.minimum(0.02, thick / 2)
        c = target - self._depth_c[:, None] * u
        angles = np.arange(n_rolls) * 2 * np.pi / n_rolls
        axes = np.einsum("nrij,nj->nri", _axis_rotation(np.repeat(u, n_rolls, 0), np.tile(angles, n)).reshape(
            n, n_rolls, 3, 3), w)  # [n,R,3]
        cc = np.repeat(c[:, None], n_rolls, 1)
        spans = []
        for sign in (1.0, -1.0):
            o = (cc + sign * radius * axes).reshape(-1, 3)
            d = (-sign * axes).reshape(-1, 3)
            lo, ri, _ = mesh.ray.intersects_location(o, d, multiple_hits=False)
            dist = np.full(len(o), 0.0)
            dist[ri] = radius - np.linalg.norm(lo - o[ri], axis=1)  # distance from c to the hit, outwards
            spans.append(dist.reshape(n, n_rolls))
        width = spans[0] + spans[1]
        out = np.empty(n)
        for i in range(n):
            aperture = APERTURE[SHAPES[shape_ids[i]].name]
            ok = np.nonzero((width[i] <= aperture) & (width[i] >= 0.005))[0]
            pick = rng.choice(ok) if len(ok) else int(np.argmin(width[i]))
            out[i] = angles[pick] + rng.uniform(-0.5, 0.5) * 2 * np.pi / n_rolls
        self._fits = (width.min(1) <= np.array([APERTURE[SHAPES[s].name] for s in shape_ids]))
        return out

    def _initial(self, mesh, grid: SDFGrid, n: int, rng: np.random.Generator):
        k = self.kit
        n_want = n
        u, target = self._targets(mesh, grid.surface, 3 * n, rng)
        n = len(u)
        shape_ids = rng.choice(len(SHAPES), size=n, p=np.asarray(self.cfg.shape_weights) / sum(self.cfg.shape_weights))
        jitter = rng.normal(scale=0.08, size=(n, N_PARAMS))
        open_p = np.stack([SHAPES[s].open for s in shape_ids]) + jitter
        closed_p = np.stack([SHAPES[s].closed for s in shape_ids]) + jitter
        open_p, closed_p = np.clip(open_p, PARAM_LO, PARAM_HI), np.clip(closed_p, PARAM_LO, PARAM_HI)
        params = torch.as_tensor(open_p, dtype=torch.float32)
        with torch.no_grad():
            v0, _ = k.forward(torch.zeros(n, 3), torch.zeros(n, 3), params)
        v0 = v0.double().numpy()
        d0 = k.palm_direction(v0)  # [n,3] in the hand frame
        # aim point in the hand frame: palm centre (power, lateral) or between thumb and index tips (pinch, tripod)
        b = k.palm_pair[1]
        palm_pt = v0[:, b] + 0.01 * d0
        pinch_pt = 0.5 * (v0[:, k.fingertips["thumb"]] + v0[:, k.fingertips["index"]])
        is_pinch = np.array([SHAPES[s].centre == "pinch" for s in shape_ids])
        aim = np.where(is_pinch[:, None], pinch_pt, palm_pt)
        # rotation: palm direction → −u, then a roll about u that puts the object's narrow side between the thumb
        # and the fingers (random among the rolls that fit the shape's aperture)
        r_align = np.stack([_rotation_aligning(d0[i], -u[i:i + 1])[0] for i in range(n)])
        # opposition axis: thumb tip → index tip (pinch, tripod); the fingers' direction (power, lateral: the object
        # lies across the palm and the fingers wrap around it)
        along = np.broadcast_to(k.rest_joints[4] - k.rest_joints[0], v0[:, 0].shape)
        w = np.where(is_pinch[:, None], v0[:, k.fingertips["index"]] - v0[:, k.fingertips["thumb"]], along)
        w = _unit(w - (w * d0).sum(1, keepdims=True) * d0)  # opposition axis in the hand frame, ⊥ palm direction
        w_world = np.einsum("nij,nj->ni", r_align, w)
        roll_angle = self._choose_roll(mesh, target, u, w_world, shape_ids, rng)
        roll = _axis_rotation(u, roll_angle)
        rot = roll @ r_align
        keep = np.nonzero(self._fits)[0][:n_want]  # candidates whose target part fits the hand
        n = len(keep)
        u, target, shape_ids, open_p, closed_p = u[keep], target[keep], shape_ids[keep], open_p[keep], closed_p[keep]
        v0, d0, aim, rot = v0[keep], d0[keep], aim[keep], rot[keep]
        depth_c, is_pinch = self._depth_c[keep], is_pinch[keep]
        # slide along u: the aim point at target + s·u; find the first s (from far) that touches, back off 2 mm
        s_grid = np.linspace(0.12, -0.06, 46)
        hand_local = torch.as_tensor(v0 - aim[:, None], dtype=torch.float32)  # [n,V,3]
        rot_t = torch.as_tensor(rot, dtype=torch.float32)
        rotated = hand_local @ rot_t.transpose(1, 2)
        base = torch.as_tensor(target, dtype=torch.float32)
        ut = torch.as_tensor(u, dtype=torch.float32)
        # what stops the approach: the palm, the proximal phalanges and the fingers that take no part (the thumb
        # and the active fingers' tips close afterwards); pinch shapes stop at the latest with the tips' midpoint
        # at the centre of the part to hold
        block = np.isin(k.link, (0, 1, 4, 7, 10))[None].repeat(n, 0)
        for i, sid in enumerate(shape_ids):
            for f in LONG_FINGERS:
                if f not in SHAPES[sid].active:
                    block[i] |= np.isin(k.link, FINGER_JOINTS[f])
        block_t = torch.as_tensor(block)
        with torch.no_grad():
            mins = torch.stack([torch.where(block_t, grid(rotated + (base + s * ut)[:, None]), math.inf).amin(1)
                                for s in s_grid], 1)  # [n,S]
        touching = (mins < 0.002).numpy()
        touching |= is_pinch[:, None] & (s_grid[None] <= -depth_c[:, None])
        first = np.where(touching.any(1), touching.argmax(1), len(s_grid) - 1)
        s_best = s_grid[np.maximum(first - 1, 0)]
        aim_world = target + s_best[:, None] * u
        # MANO: v = R (v_rest − J0) + J0 + t; we want R (aim − J0) + J0 + t = aim_world
        j0 = k.rest_joints[0]
        transl = aim_world - np.einsum("nij,nj->ni", rot, aim - j0) - j0
        return dict(u=u, target=target, shape=shape_ids, open=open_p, closed=closed_p, rot=rot, transl=transl)

    # -- closing (GraspIt's auto-grasp) ----------------------------------------------------------------------------

    def _close(self, grid: SDFGrid, go: torch.Tensor, tr: torch.Tensor, open_p: np.ndarray, closed_p: np.ndarray):
        k = self.kit
        n = len(open_p)
        lo = torch.as_tensor(open_p, dtype=torch.float32)
        delta = torch.as_tensor(closed_p - open_p, dtype=torch.float32) / self.cfg.close_steps
        params = lo.clone()
        moving = torch.ones(n, N_PARAMS, dtype=torch.bool)
        # which parameters move each link: a link stops with its own and the proximal joints' parameters
        link_params = _link_parameters()
        link_of = torch.as_tensor(k.link)
        for _ in range(self.cfg.close_steps):
            trial = params + delta * moving
            with torch.no_grad():
                v, _ = k.forward(go, tr, trial)
                sd = grid(v)  # [n,V]
            # per link: min distance
            link_min = torch.full((n, 16), math.inf).scatter_reduce(1, link_of.expand(n, -1), sd, reduce="amin")
            hit = link_min < 0.0015
            stop = torch.zeros(n, N_PARAMS, dtype=torch.bool)
            for link, cols in link_params.items():
                if link == 0:
                    continue
                stop[:, cols] |= hit[:, link:link + 1]
            too_deep = link_min < -0.001
            bad = torch.zeros(n, N_PARAMS, dtype=torch.bool)
            for link, cols in link_params.items():
                if link == 0:
                    continue
                bad[:, cols] |= too_deep[:, link:link + 1]
            params = torch.where(bad, params, trial)  # a step that pushed a link in is not taken
            moving &= ~stop
            if not moving.any():
                break
        return params

    # -- refinement -----------------------------------------------------------------------------------------------

    def _refine(self, grid: SDFGrid, go: torch.Tensor, tr: torch.Tensor, params: torch.Tensor, prior: torch.Tensor,
                active: torch.Tensor, palm_contact: torch.Tensor, iterations: int | None = None, lr_scale: float = 1.0,
                pen_scale: float = 1.0):
        k, cfg = self.kit, self.cfg
        go = go.clone().requires_grad_(True)
        tr = tr.clone().requires_grad_(True)
        params = params.clone().requires_grad_(True)
        opt = torch.optim.Adam([{"params": [go], "lr": cfg.lr_orient * lr_scale},
                                {"params": [tr], "lr": cfg.lr_transl * lr_scale},
                                {"params": [params], "lr": cfg.lr_params * lr_scale}])
        thumb = FINGERS.index("thumb")
        for _ in range(cfg.iterations if iterations is None else iterations):
            opt.zero_grad()
            v, j = k.forward(go, tr, params)
            sd = grid(v)
            loss = self._loss(grid, v, j, sd, params, prior, active, palm_contact, thumb, pen_scale)
            loss.sum().backward()
            opt.step()
            with torch.no_grad():
                params.copy_(k.fingers.clamp(params))
        return go.detach(), tr.detach(), params.detach()

    def _loss(self, grid, v, j, sd, params, prior, active, palm_contact, thumb, pen_scale=1.0):
        cfg = self.cfg
        pen = torch.relu(-0.0002 - sd)  # touching and a little sinking in are free
        l_pen = pen_scale * (cfg.w_pen * (pen ** 2).sum(1) + 30.0 * pen.amax(1))
        # contact attraction: each active finger's nearest inner vertex onto the surface
        mins, args = [], []
        for r in self._regions:
            m, a = sd[:, r].min(1)
            mins.append(m)
            args.append(r[a])
        mins = torch.stack(mins, 1)  # [B,5]
        l_contact = cfg.w_contact * ((mins.clamp_min(0) ** 2) * active).sum(1)
        pm = sd[:, self._palm].min(1).values
        l_contact = l_contact + cfg.w_contact * palm_contact * pm.clamp_min(0) ** 2
        # all inner vertices near the surface: a gentle pull, for snug, broad contact
        si = sd[:, self._inner]
        near = (si < 0.02) & (si > 0)
        l_inner = cfg.w_inner * (si.clamp_min(0) * near).sum(1) / 100
        # thumb opposition: the thumb's contact normal against the mean of the other active fingers' normals
        idx = torch.stack(args, 1)  # [B,5]
        pts = torch.gather(v, 1, idx[..., None].expand(-1, -1, 3))
        nrm = grid.normal(pts)
        others = active.clone()
        others[:, thumb] = 0
        mean_n = (nrm * others[..., None]).sum(1) / others.sum(1, keepdim=True).clamp_min(1)
        l_opp = cfg.w_opposition * (1 + (nrm[:, thumb] * mean_n).sum(-1))
        # balance: the inward normals at the active contacts (and the palm's) should be able to cancel out
        pidx = self._palm[sd[:, self._palm].argmin(1)]
        pn = grid.normal(v[torch.arange(len(v)), pidx])
        total = (nrm * active[..., None]).sum(1) + pn * palm_contact[:, None]
        count = active.sum(1) + palm_contact
        l_opp = l_opp + cfg.w_balance * (total.norm(dim=-1) / count) ** 2
        # finger-finger collisions: spheres on the bones of different fingers
        l_self = cfg.w_self * _self_collision(j, v, self.kit.tip_ids)
        l_prior = cfg.w_prior * ((params - prior) ** 2).sum(1)
        return l_pen + l_contact + l_inner + l_opp + l_self + l_prior

    def _relax(self, grid: SDFGrid, go: torch.Tensor, tr: torch.Tensor, params: torch.Tensor, limit: float = 0.0007):
        """Undo small residual penetrations: a finger link deeper than ``limit`` opens its own joint a little, a
        palm that is too deep backs the hand off along the palm direction, a few steps."""
        k = self.kit
        n = len(params)
        link_of = torch.as_tensor(k.link)
        own = {link: cols[-1:] if link not in (1, 4, 7, 10, 13) else cols[:1]
               for link, cols in _link_parameters().items() if link}
        for _ in range(self.cfg.relax_steps):
            with torch.no_grad():
                v, _ = k.forward(go, tr, params)
                sd = grid(v)
            link_min = torch.full((n, 16), math.inf).scatter_reduce(1, link_of.expand(n, -1), sd, reduce="amin")
            deep = link_min < -limit
            if not deep.any():
                break
            step = torch.zeros_like(params)
            for link, cols in own.items():
                step[:, cols] -= 0.04 * deep[:, link:link + 1]
            params = k.fingers.clamp(params + step)
            d = k.palm_direction(v)
            tr = tr - 0.0007 * d * deep[:, :1]
        return tr, params

    # -- acceptance -----------------------------------------------------------------------------------------------

    def check(self, vertices: np.ndarray, exact: MeshSDF, normals: MeshNormals,
              approx: np.ndarray | None = None) -> dict:
        """Acceptance check of one right hand [V,3] against the exact SDF (see module docstring), on the vertices and
        the face centroids. ``approx``: approximate signed distances of those points (the grid's); points farther
        than 1 cm by it are not evaluated exactly (they can neither touch nor penetrate)."""
        k, cfg = self.kit, self.cfg
        cent = vertices[k.faces].mean(1)
        pts = np.concatenate([vertices, cent])
        if approx is None:
            sd_all = exact.signed_distance(pts)
        else:
            sd_all = np.asarray(approx, dtype=np.float64).copy()
            near = sd_all < 0.01
            sd_all[near] = exact.signed_distance(pts[near])
        sd = sd_all[:len(vertices)]
        max_pen = float(max(0.0, -sd_all.min()))
        touch = sd <= cfg.contact
        fingers = np.array([bool(touch[k.finger_of_vertex == fi].any()) for fi in range(5)])
        # one contact per touching link: its deepest vertex, projected onto the surface
        pts, nrm = [], []
        for link in range(16):
            ids = np.nonzero(touch & (k.link == link))[0]
            if len(ids) == 0:
                continue
            order = ids[np.argsort(sd[ids])]
            picks = [order[0]]
            if link == 0 and len(order) > 1:  # the palm is large: add its contact vertex farthest from the first
                far = order[np.argmax(np.linalg.norm(vertices[order] - vertices[order[0]], axis=1))]
                picks.append(far)
            foot, n = normals.closest(vertices[picks])
            pts.append(foot)
            nrm.append(n)
        if pts:
            fc, eps = force_closure(np.concatenate(pts), np.concatenate(nrm), friction=cfg.friction)
        else:
            fc, eps = False, 0.0
        n_other = int(fingers[[0, 1, 2, 3]].sum())
        return {"max_penetration_m": max_pen, "contact_fingers": fingers, "force_closure": fc, "fc_epsilon": eps,
                "contact_ratio": float(np.mean(sd <= CONTACT_M)),
                "penetration_ok": max_pen <= cfg.max_penetration,
                "contact_ok": bool(fingers[4]) and n_other >= 2, "signed_distances": sd}

    # -- one object -----------------------------------------------------------------------------------------------

    def synthesize(self, mesh: trimesh.Trimesh, per_object: int, seed: int,
                   progress: Callable[[int], None] | None = None) -> ObjectResult:
        """Up to ``per_object`` accepted grasps for one (watertight, bbox-centred) mesh; deterministic in seed."""
        t0 = time.perf_counter()
        cfg, k = self.cfg, self.kit
        rng = np.random.Generator(np.random.PCG64(seed))
        grid = SDFGrid(mesh, max_cells=cfg.grid_cells, seed=int(rng.integers(2**31)))
        exact = MeshSDF(mesh.vertices, mesh.faces)
        normals = MeshNormals(mesh)
        accepted: list[GraspRecord] = []
        rejected = {"penetration": 0, "contact": 0, "force_closure": 0, "prefilter": 0}
        n_cand = 0
        for round_ in range(cfg.max_rounds):
            if len(accepted) >= per_object or (round_ > 0 and not accepted):
                break  # done, or an object this hand can hardly hold: no more rounds on it
            init = self._initial(mesh, grid, cfg.candidates, rng)
            n = len(init["u"])
            if n == 0:
                continue
            n_cand += n
            go = torch.as_tensor(_matrix_to_aa(init["rot"]), dtype=torch.float32)
            tr = torch.as_tensor(init["transl"], dtype=torch.float32)
            params = self._close(grid, go, tr, init["open"], init["closed"])
            active = torch.as_tensor(np.array([[f in SHAPES[s].active for f in FINGERS] for s in init["shape"]]),
                                     dtype=torch.float32)
            palm_c = torch.as_tensor([float(SHAPES[s].palm_contact) for s in init["shape"]])
            go, tr, params = self._refine(grid, go, tr, params, params.clone(), active, palm_c)
            # squeeze: close once more from where the refinement left the fingers (links in contact stay)
            params = self._close(grid, go, tr, params.numpy().astype(np.float64), init["closed"])
            tr, params = self._relax(grid, go, tr, params)
            with torch.no_grad():
                v, _ = k.forward(go, tr, params)
                sd = grid(v)
            v = v.double().numpy()
            sd = sd.numpy()
            # cheap prefilter on the grid before the exact check: little penetration, thumb and two fingers near
            near = sd <= 0.003
            fingers = np.stack([near[:, k.finger_of_vertex == fi].any(1) for fi in range(5)], 1)
            pre = (sd.min(1) > -cfg.max_penetration - 0.002) & fingers[:, 4] & (fingers[:, :4].sum(1) >= 2)
            rejected["prefilter"] += int((~pre).sum())
            cent = torch.as_tensor(v[:, k.faces].mean(2), dtype=torch.float32)
            with torch.no_grad():
                sd_cent = grid(cent).numpy()
            for i in np.nonzero(pre)[0]:
                if len(accepted) >= per_object:
                    break
                res = self.check(v[i], exact, normals, approx=np.concatenate([sd[i], sd_cent[i]]))
                if not res["penetration_ok"]:
                    rejected["penetration"] += 1
                    continue
                if not res["contact_ok"]:
                    rejected["contact"] += 1
                    continue
                if not res["force_closure"]:
                    rejected["force_closure"] += 1
                    continue
                accepted.append(self._record(v[i], go[i].double().numpy(), tr[i].double().numpy(),
                                             params[i], init["u"][i], int(init["shape"][i]), res, normals,
                                             rng))
                if progress is not None:
                    progress(1)
        return ObjectResult(accepted, n_cand, rejected, time.perf_counter() - t0)

    def _record(self, v, go, tr, params, u, shape, res, normals: MeshNormals, rng) -> GraspRecord:
        k = self.kit
        hand_pose = k.fingers.pose(params[None].float())[0].double().numpy()
        ids = k.interaction_ids
        foot, _ = normals.closest(v[ids])
        inter = v[ids] - foot
        palm = k.palm_direction(v)
        rot = np.eye(3)
        if self.cfg.rotate_yaw:
            a = rng.uniform(0, 2 * np.pi)
            rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        j0 = k.rest_joints[0]
        go_w, tr_w = transform_mano(go, tr, rot, np.zeros(3), j0)
        return GraspRecord(
            global_orient=go_w, hand_pose=hand_pose, transl=tr_w, betas=np.zeros(10),
            palm_direction=rot @ palm, approach_direction=rot @ u, interaction=inter @ rot.T,
            object_rotation=rot, object_translation=np.zeros(3), shape=shape,
            max_penetration_m=res["max_penetration_m"], contact_fingers=res["contact_fingers"],
            contact_ratio=res["contact_ratio"], fc_epsilon=res["fc_epsilon"])


def _link_parameters() -> dict[int, list[int]]:
    """Finger parameter columns that move each link (the link's own joint and the proximal joints of its finger)."""
    out: dict[int, list[int]] = {0: []}
    for fi, f in enumerate(LONG_FINGERS):
        ids = FINGER_JOINTS[f]
        cols = [[fi * 4, fi * 4 + 1], [fi * 4 + 2], [fi * 4 + 3]]
        for k, link in enumerate(ids):
            out[link] = [c for part in cols[:k + 1] for c in part]
    ids = FINGER_JOINTS["thumb"]
    cols = [[16, 17], [18], [19]]
    for k, link in enumerate(ids):
        out[link] = [c for part in cols[:k + 1] for c in part]
    return out


def _self_collision(j: torch.Tensor, v: torch.Tensor, tip_ids: np.ndarray, radius: float = 0.0085) -> torch.Tensor:
    """Overlap penalty of spheres along the bones of different fingers (long fingers only with their neighbours
    and the thumb) [B]."""
    tips = v[:, torch.as_tensor(tip_ids)]  # [B,5,3] in FINGERS order
    pts = []
    for fi, f in enumerate(FINGERS):
        a, b, c = FINGER_JOINTS[f]
        chain = [j[:, a], j[:, b], j[:, c], tips[:, fi]]
        seg = []
        for s in range(3):
            for t in (0.0, 0.5):
                seg.append(chain[s] + t * (chain[s + 1] - chain[s]))
        seg.append(chain[3])
        pts.append(torch.stack(seg, 1))  # [B,7,3]
    p = torch.stack(pts, 1)  # [B,5,7,3]
    b = p.shape[0]
    flat = p.reshape(b, -1, 3)
    d = torch.cdist(flat, flat)
    finger = torch.arange(5).repeat_interleave(7)
    pos = torch.arange(7).repeat(5)
    mask = (finger[:, None] != finger[None]) & (pos[:, None] > 1) & (pos[None] > 1)  # skip the knuckle area
    over = torch.relu(2 * radius - d) * mask
    return (over ** 2).sum((1, 2)) / 2


# ------------------------------------------------------------------------------------------------------------------
# Frames and mirroring
# ------------------------------------------------------------------------------------------------------------------

def transform_mano(global_orient: np.ndarray, transl: np.ndarray, rot: np.ndarray, t: np.ndarray,
                   j0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MANO (global_orient, transl) of a hand after the rigid motion x → rot·x + t of the whole scene.

    MANO: v = R0 (v_rest − J0) + J0 + transl. Moved: rot·v + t = (rot R0)(v_rest − J0) + J0 + transl', with
    transl' = rot (J0 + transl) + t − J0. ``j0``: the root joint of the shaped rest hand."""
    r0 = _aa_to_matrix(np.asarray(global_orient, dtype=np.float64))
    go = _matrix_to_aa(np.asarray(rot) @ r0)
    tr = np.asarray(rot) @ (j0 + np.asarray(transl)) + np.asarray(t) - j0
    return go, tr


def mirror_grasp(global_orient: np.ndarray, hand_pose: np.ndarray, transl: np.ndarray) -> dict[str, np.ndarray]:
    """Left-hand MANO parameters of the x-mirrored right grasp (DESIGN §3): rotations (x, y, z) → (x, −y, −z),
    translation x → −x. Posing MANO_LEFT with them gives M·(right vertices) when MANO_LEFT is the mirror of
    MANO_RIGHT (its root joint J0ˡ = M·J0ʳ); works on [..., n] arrays."""
    flip = np.array([1.0, -1.0, -1.0])
    go = np.asarray(global_orient, dtype=np.float64) * flip
    hp = (np.asarray(hand_pose, dtype=np.float64).reshape(*np.shape(hand_pose)[:-1], 15, 3) * flip).reshape(
        np.shape(hand_pose))
    tr = np.asarray(transl, dtype=np.float64) * np.array([-1.0, 1.0, 1.0])
    return {"global_orient": go, "hand_pose": hp, "transl": tr}


# ------------------------------------------------------------------------------------------------------------------
# Data sets: objects, shards, manifest
# ------------------------------------------------------------------------------------------------------------------

SHARD_ARRAYS = ("global_orient", "hand_pose", "transl", "betas", "palm_direction", "approach_direction",
                "interaction", "object_rotation", "object_translation", "shape", "max_penetration_m",
                "contact_fingers", "contact_ratio", "fc_epsilon")


def select_objects(n: int, split: str, object_seed: int = 0, families: Sequence[str] | None = None):
    """The first ``n`` object specs of a split, round-robin over the families (all, or ``families``;
    deterministic)."""
    from service.procedural.objects import FAMILIES, list_objects

    per_family: dict[str, list] = {f: [] for f in (FAMILIES if families is None else families)}
    n_per = 8
    while True:
        specs = [s for s in list_objects(n_per, seed=object_seed) if s.split == split]
        for f in per_family:
            per_family[f] = [s for s in specs if s.family == f]
        avail = sum(len(v) for v in per_family.values())
        if avail >= n or n_per > 100_000:
            break
        n_per *= 2
    out, i = [], 0
    while len(out) < n and any(i < len(v) for v in per_family.values()):
        for f in per_family:
            if i < len(per_family[f]) and len(out) < n:
                out.append(per_family[f][i])
        i += 1
    return out


def _object_seed(seed: int, object_id: str) -> int:
    ss = np.random.SeedSequence([seed, zlib.crc32(object_id.encode())])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def _stack(records: Sequence[GraspRecord]) -> dict[str, np.ndarray]:
    out = {}
    for name in SHARD_ARRAYS:
        vals = [getattr(r, name) for r in records]
        dtype = {"shape": np.int16, "contact_fingers": bool}.get(name, np.float32)
        out[name] = np.asarray(vals, dtype=dtype)
    return out


def synthesize_dataset(out_dir: str | Path, n_objects: int, per_object: int, split: str = "train", seed: int = 0,
                       object_seed: int = 0, shard_size: int = 4000, config: SynthConfig | None = None,
                       command: str = "", progress: Callable[[int], None] | None = None,
                       on_object: Callable[[str, ObjectResult], None] | None = None,
                       time_budget_s: float | None = None, families: Sequence[str] | None = None) -> dict:
    """Synthesise grasps for ``n_objects`` objects of ``split`` and write ``grasps_<split>_<k>.npz`` shards plus
    ``manifest_<split>.json``; returns the manifest dict. With ``time_budget_s``, stops after the object during
    which the budget ran out (the manifest says so: ``complete`` false, ``n_objects`` the objects done)."""
    from service.procedural.objects import generate

    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = config or SynthConfig()
    synth = GraspSynthesizer(config=cfg)
    specs = select_objects(n_objects, split, object_seed, families)
    records: list[GraspRecord] = []
    obj_index: list[int] = []
    objects = []
    shards = []
    n_cand = 0
    rejected: dict[str, int] = {}
    t_objects = 0.0
    per_family: dict[str, int] = {}

    def flush() -> None:
        if not records:
            return
        arrays = _stack(records)
        arrays["object_index"] = np.asarray(obj_index, dtype=np.int32)
        path = out / f"grasps_{split}_{len(shards):03d}.npz"
        np.savez_compressed(path, **arrays)
        shards.append({"path": path.name, "count": len(records), "sha256": sha256_file(path)})
        records.clear()
        obj_index.clear()

    stopped_early = False
    for oi, spec in enumerate(specs):
        if time_budget_s is not None and time.perf_counter() - t0 > time_budget_s:
            stopped_early = True
            break
        obj = generate(spec)
        t1 = time.perf_counter()
        res = synth.synthesize(obj.mesh, per_object, _object_seed(seed, spec.object_id), progress)
        t_objects += time.perf_counter() - t1
        n_cand += res.candidates
        for key, val in res.rejected.items():
            rejected[key] = rejected.get(key, 0) + val
        objects.append({"object_id": spec.object_id, "family": spec.family, "index": spec.index, "seed": spec.seed,
                        "split": spec.split, "held_out_family": spec.held_out_family, "accepted": len(res.grasps),
                        "candidates": res.candidates, "seconds": round(res.seconds, 3),
                        "content_sha256": obj.content_hash()})
        per_family[spec.family] = per_family.get(spec.family, 0) + len(res.grasps)
        records.extend(res.grasps)
        obj_index.extend([oi] * len(res.grasps))
        if on_object is not None:
            on_object(spec.object_id, res)
        if len(records) >= shard_size:
            flush()
    flush()
    total = sum(s["count"] for s in shards)
    k = synth.kit
    elapsed = time.perf_counter() - t0
    manifest = {
        "format": "grasp-synth-v1",
        "split": split,
        "command": command,
        "seed": seed,
        "object_seed": object_seed,
        "n_objects": len(objects),
        "n_objects_requested": n_objects,
        "complete": not stopped_early,
        "per_object": per_object,
        "count": total,
        "candidates": n_cand,
        "acceptance_rate": total / max(n_cand, 1),
        "rejected": rejected,
        "per_family": per_family,
        "timings": {"total_s": round(elapsed, 2), "synthesis_s": round(t_objects, 2),
                    "accepted_per_minute": round(60 * total / max(elapsed, 1e-9), 2)},
        "shards": shards,
        "objects": objects,
        "hand": {"asset": HAND_ASSET, "side": "right", "betas": "zeros", "flat_hand_mean": True, "use_pca": False,
                 "palm_direction_vertices": list(k.palm_pair), "interaction_vertices": k.interaction_ids.tolist()},
        "criteria": {"max_penetration_m": cfg.max_penetration, "contact_m": cfg.contact, "friction": cfg.friction,
                     "fc_min_epsilon": FC_MIN_EPSILON, "fingers": "thumb + at least 2 others"},
        "shapes": list(SHAPE_NAMES),
        "fingers": list(FINGERS),
        "frame": ("object = objects.generate(spec).mesh (bbox-centred, z-up) posed by world = R·v + t with "
                  "object_rotation R (a random yaw), object_translation t; MANO parameters, palm/approach "
                  "directions and the interaction field are in that world frame"),
        "config": {key: (list(val) if isinstance(val, tuple) else val) for key, val in cfg.__dict__.items()},
    }
    (out / f"manifest_{split}.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def load_grasps(directory: str | Path, split: str) -> tuple[dict[str, np.ndarray], dict]:
    """All shards of one split concatenated (arrays keyed as in :data:`SHARD_ARRAYS` plus ``object_index``) and the
    manifest. Checks each shard's sha256 and count against the manifest."""
    d = Path(directory)
    manifest = json.loads((d / f"manifest_{split}.json").read_text())
    parts = []
    for shard in manifest["shards"]:
        path = d / shard["path"]
        if sha256_file(path) != shard["sha256"]:
            raise ValueError(f"{path}: sha256 does not match the manifest")
        with np.load(path, allow_pickle=False) as z:
            arrays = {key: z[key] for key in z.files}
        if len(arrays["global_orient"]) != shard["count"]:
            raise ValueError(f"{path}: {len(arrays['global_orient'])} grasps, manifest says {shard['count']}")
        parts.append(arrays)
    if not parts:
        return {}, manifest
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}, manifest


def render_preview(directory: str | Path, split: str, path: str | Path, n: int = 12, seed: int = 0,
                   size: int = 220) -> Path:
    """A grid PNG of ``n`` random grasps of a split (as many families as possible), each hand on its posed object
    from two views at right angles, each about 20° off the plane perpendicular to the approach direction (so the
    contact between hand and object is in sight)."""
    from service.core.bodies.registry import BodyModels
    from service.core.render import PALETTE, MeshItem, encode_png, render_views
    from service.procedural.objects import generate, list_objects

    g, manifest = load_grasps(directory, split)
    hand = BodyModels().get(HAND_ASSET)
    rng = np.random.Generator(np.random.PCG64(seed))
    fam = np.array([manifest["objects"][i]["family"] for i in g["object_index"]])
    order = rng.permutation(len(fam))
    picks, seen = [], set()
    for i in order:  # one per family first, then the rest
        if fam[i] not in seen:
            picks.append(int(i))
            seen.add(fam[i])
    picks += [int(i) for i in order if int(i) not in picks]
    picks = picks[:n]
    meshes: dict[int, trimesh.Trimesh] = {}
    tiles = []
    for i in picks:
        oi = int(g["object_index"][i])
        if oi not in meshes:
            entry = manifest["objects"][oi]
            spec = next(s for s in list_objects(entry["index"] + 1, seed=manifest["object_seed"])
                        if s.object_id == entry["object_id"])
            meshes[oi] = generate(spec).mesh
        mesh = meshes[oi]
        r, t = g["object_rotation"][i], g["object_translation"][i]
        with torch.no_grad():
            v = hand(global_orient=torch.as_tensor(g["global_orient"][i:i + 1]),
                     hand_pose=torch.as_tensor(g["hand_pose"][i:i + 1]),
                     transl=torch.as_tensor(g["transl"][i:i + 1])).vertices[0].double().numpy()
        u = g["approach_direction"][i].astype(np.float64)
        side = _unit(np.cross(u, [0.0, 0.0, 1.0]) if abs(u[2]) < 0.95 else np.cross(u, [1.0, 0.0, 0.0]))
        views = [_unit(side + 0.35 * u), _unit(np.cross(u, side) + 0.35 * u)]
        views = [(w[0], w[2], -w[1]) for w in views]  # render_views(up="z") takes y-up view vectors
        items = [MeshItem(np.asarray(mesh.vertices) @ r.T + t, np.asarray(mesh.faces), PALETTE["object"]),
                 MeshItem(v, hand.faces, PALETTE["hand"])]
        tiles.append(render_views(items, views=views, size=size, up="z"))
    cols = 3
    while len(tiles) % cols:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.concatenate(tiles[k:k + cols], 1) for k in range(0, len(tiles), cols)]
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(encode_png(np.concatenate(rows, 0)))
    return out
