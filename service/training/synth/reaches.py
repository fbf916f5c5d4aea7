"""Reaching-pose synthesiser: SMPL-X bodies whose right wrist is on a target with a requested arm direction.

Training data for CReach (issue 5), made with the shipped stand-in body instead of GRAB/CIRCLE captures. Every
record is in CReach's canonical training frame (research notes §1.3, §2.3): y-up, floor at y = 0 (the lowest vertex
of the body), the body facing +z (the horizontal projection of the root's local z axis is +z), and the reaching
wrist at x = z = 0, so the wrist target is (0, h, 0).

How a batch is made (all batched torch on the CPU):

1. **Targets.** Per target: gender (female/male), betas ~ N(0, I) clipped, a wrist height h in [0.05, 2.0] m and an
   arm direction d (wrist -> elbow unit vector) whose elevation lies in a height-dependent reachable band
   (:func:`elevation_band`: the elbow is above the wrist for floor targets and below it for overhead ones) and
   whose azimuth is mostly straight back towards the body (the whole-body stage always asks for that) with some
   lateral spread.
2. **Starts.** Several starting poses per target from a style library (stand, stretch, tiptoe, stoop, squat,
   kneel on one knee, kneel on both, lunge), drawn with height-band weights and randomised; each start also draws
   a rest style for the other arm (hanging, hand on the hip, forward, out for balance, on the thigh) and relaxed
   finger curls. The start doubles as the style's pose prior.
3. **Inverse kinematics.** Adam on global orient, translation and the 21 body joints of an own differentiable
   forward-kinematics + linear-blend-skinning of a vertex subset (soles, knees, the simplified body, gaze pair),
   exact for the stand-in (its pose correctives are zero; finger poses are folded into the wrist frames). Terms:
   wrist on target, arm direction, facing +z, no vertex below the floor and each foot (or kneeling knee) on it,
   flat feet unless the style lifts the heels, centre of mass of the skinned mesh (lumped vertex masses from the
   mesh's own volume) over the support, joint limits on every body joint, gaze at the target, arms outside torso,
   legs and head capsules, and the style prior (annealed).
4. **Verification** with the ``smplx`` library on the full mesh, after the exact canonicalisation (yaw about the
   wrist, wrist to x = z = 0, lowest vertex to y = 0): wrist error <= 1 cm, arm direction error <= 3 deg, centre of
   mass (volume centroid of the closed posed mesh) inside the convex hull of the floor contacts, joint limits,
   gaze angle, arm-torso clearance. Failures are rejected; the best few passing starts per target are kept,
   preferring distinct styles.
5. **Mirroring** (research notes §2.5): each kept right reach gets its exact mirror as a left reach (M·R·M on every
   joint rotation, left/right slots swapped, transl.x negated), so the two sides balance exactly.

Records (:data:`RECORD_FIELDS`) hold the CReach conditions in the notes' order (``condition`` = wrist height 1,
arm direction 3, betas 10, grasp type 1) and what training needs to pose the body (full pose, transl, betas,
gender).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from service.core.bodies import assets as body_assets
from service.core.bodies.hand_poses import curl_pose
from service.core.bodies.joints import SMPLX_PARENTS, mirror_full_pose
from service.core.checksums import sha256_file
from service.core.rotations import axis_angle_to_matrix

# ---------------------------------------------------------------------------------------------------------------
# constants
# ---------------------------------------------------------------------------------------------------------------

NUM_JOINTS = 55
NUM_BODY = 22  # pelvis + 21 body joints: the optimised ones
R_SHOULDER, R_ELBOW, R_WRIST = 17, 19, 21
L_SHOULDER, L_ELBOW, L_WRIST = 16, 18, 20
HEAD = 15
GENDERS = ("female", "male")  # gender code 0 / 1, as in CReach's data (1 male, 0 female)

HEIGHT_RANGE = (0.05, 2.0)
HEIGHT_BANDS = ((0.05, 0.4, "floor"), (0.4, 0.8, "low"), (0.8, 1.3, "middle"), (1.3, 1.7, "high"),
                (1.7, 2.0001, "overhead"))

STYLES = ("stand", "stretch", "tiptoe", "stoop", "squat", "kneel_one", "kneel_two", "lunge")
ARM_STYLES = ("hang", "bent", "forward", "balance", "thigh")

# The fields of a record, in the order they are stored, with their per-record shapes.
RECORD_FIELDS: dict[str, tuple[int, ...]] = {
    "condition": (15,),        # CReach decoder condition: height 1, dir 3, betas 10, grasp_type 1 (notes §1.3)
    "fullpose": (165,),        # axis-angle, 55 joints in SMPL-X order (global orient first), flat_hand_mean
    "transl": (3,),            # SMPL-X transl in the canonical frame
    "transl_rel": (3,),        # transl minus the reaching wrist joint (CReach's trans target)
    "wrist": (3,),             # the reaching wrist joint (x = z = 0 up to rounding)
    "height": (),              # wrist height = CReach's obj_loc
    "direction": (3,),         # unit (elbow - wrist) of the reaching arm
    "betas": (10,),
    "gender": (),              # 0 female, 1 male
    "grasp_type": (),          # 0 right, 1 left
    "target_height": (),       # the sampled target height
    "target_direction": (3,),  # the sampled arm direction
    "wrist_error": (),         # metres, |wrist - target|
    "direction_error_deg": (),
    "com_margin": (),          # metres the centre of mass lies inside the support polygon
    "gaze_error_deg": (),
    "style": (),               # index into STYLES
    "arm_style": (),           # index into ARM_STYLES
    "target_id": (),           # records of one target (kept starts and mirrors) share it
    "reach_id": (),            # a right reach and its mirror share it
}


def height_band(h: np.ndarray | float) -> np.ndarray:
    """Index into HEIGHT_BANDS of each height."""
    edges = np.array([b[1] for b in HEIGHT_BANDS[:-1]])
    return np.searchsorted(edges, np.asarray(h), side="right")


# ---------------------------------------------------------------------------------------------------------------
# joint limits (axis-angle components, radians) for the right side and the midline; the left side is mirrored
# ---------------------------------------------------------------------------------------------------------------
# Axes at rest (T-pose, y-up, facing +z): knee flexion is +x, hip flexion -x, spine/neck forward bend +x, ankle
# plantar flexion +x; for the right arm (along -x) shoulder "down" is +z, "forward" +y, elbow flexion +y, wrist
# palm-ward flexion +z. Checked on renders.

_LIMITS_RIGHT = {
    2: ((-2.4, 0.55), (-0.7, 0.7), (-0.7, 0.3)),     # right hip: flex(-x)/ext, rotation, abduction (-z)
    3: ((-0.3, 0.8), (-0.25, 0.25), (-0.15, 0.15)),  # spine1
    5: ((0.0, 2.6), (-0.25, 0.25), (-0.15, 0.15)),    # right knee
    6: ((-0.3, 0.6), (-0.25, 0.25), (-0.15, 0.15)),  # spine2
    8: ((-0.6, 1.0), (-0.4, 0.4), (-0.35, 0.35)),    # right ankle
    9: ((-0.3, 0.5), (-0.25, 0.25), (-0.15, 0.15)),  # spine3
    11: ((-0.9, 0.3), (-0.15, 0.15), (-0.15, 0.15)),  # right foot (toes)
    12: ((-0.6, 0.8), (-0.8, 0.8), (-0.5, 0.5)),     # neck
    14: ((-0.3, 0.3), (-0.4, 0.4), (-0.6, 0.25)),    # right collar (elevation -z)
    15: ((-0.6, 0.7), (-0.8, 0.8), (-0.5, 0.5)),     # head
    17: ((-1.6, 1.6), (-1.0, 1.8), (-1.8, 1.6)),     # right shoulder
    19: ((-0.8, 0.8), (-0.05, 2.6), (-0.25, 0.25)),  # right elbow
    21: ((-1.0, 1.0), (-0.6, 0.6), (-1.2, 1.3)),     # right wrist
}
_MIRROR_SLOT = {2: 1, 5: 4, 8: 7, 11: 10, 14: 13, 17: 16, 19: 18, 21: 20}


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) [22, 3] axis-angle component limits; row 0 (global orient) is unbounded."""
    lo = np.full((NUM_BODY, 3), -np.inf)
    hi = np.full((NUM_BODY, 3), np.inf)
    for j, lim in _LIMITS_RIGHT.items():
        lim = np.array(lim)
        lo[j], hi[j] = lim[:, 0], lim[:, 1]
        if j in _MIRROR_SLOT:  # mirrored: x kept, y and z negate (so their ranges swap ends)
            m = _MIRROR_SLOT[j]
            lo[m] = [lim[0, 0], -lim[1, 1], -lim[2, 1]]
            hi[m] = [lim[0, 1], -lim[1, 0], -lim[2, 0]]
    return lo, hi


def _mirror_side(v: np.ndarray) -> np.ndarray:
    """A right-side joint rotation (axis-angle [..., 3]) as the same rotation of the left side."""
    return v * np.array([1.0, -1.0, -1.0])


# ---------------------------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------------------------

@dataclass
class SynthConfig:
    targets_per_batch: int = 24
    starts_per_target: int = 5
    keep_per_target: int = 3
    iterations: int = 120
    lr: float = 0.03
    betas_clip: float = 2.0
    wrist_tol_m: float = 0.01
    direction_tol_deg: float = 3.0
    gaze_tol_deg: float = 40.0
    limit_tol_rad: float = 0.05
    floor_contact_m: float = 0.015   # vertices this close to the floor support the body
    com_margin_m: float = 0.0        # the centre of mass must lie this far inside the support polygon
    torso_clearance_m: float = 0.0   # arm points may not enter the shrunk torso capsules
    threads: int = 1
    com_refresh: tuple[float, ...] = (0.5, 0.8)  # fractions of the iterations at which the COM correction updates
    # Off for the committed datasets/reaches (made without it): when on, a kneeling style is accepted only with its
    # kneeling knee within ``kneel_contact_m`` of the floor (about 40 % of kneel_one solves end as deep lunges).
    require_kneel_contact: bool = False
    kneel_contact_m: float = 0.03


# ---------------------------------------------------------------------------------------------------------------
# body kit: per-gender constant tensors
# ---------------------------------------------------------------------------------------------------------------

def _parents_np() -> np.ndarray:
    return np.array(SMPLX_PARENTS)


def _anchor(j: int) -> int:
    """The body joint (< 22) whose frame carries joint j (jaw and eyes: head; fingers: their wrist)."""
    p = _parents_np()
    while j >= NUM_BODY:
        j = int(p[j])
    return j


ANCHORS = np.array([_anchor(j) for j in range(NUM_JOINTS)])


class BodyKit:
    """The stand-in SMPL-X arrays of one gender, as float64 numpy, plus the vertex subsets the solver skins.

    The subsets are chosen on the female body and shared (both genders have the same topology), so one solver
    batch can mix genders."""

    def __init__(self, gender: str, root: Path = body_assets.STANDIN_DIR, like: BodyKit | None = None):
        d = np.load(root / "smplx" / f"SMPLX_{gender.upper()}.npz")
        self.gender = gender
        self.v_template = d["v_template"].astype(np.float64)
        self.shapedirs = d["shapedirs"][..., :10].astype(np.float64)
        self.J_regressor = np.asarray(d["J_regressor"], dtype=np.float64)
        self.weights = d["weights"].astype(np.float64)
        self.faces = d["f"].astype(np.int64)
        self.J_shapedirs = np.einsum("jv,vcb->jcb", self.J_regressor, self.shapedirs)
        self.J_template = self.J_regressor @ self.v_template
        anchor_w = np.zeros((len(self.v_template), NUM_BODY))
        np.add.at(anchor_w.T, ANCHORS, self.weights.T)
        self.anchor_weights = anchor_w  # [V,22] skinning weights folded onto the body joints
        self._interior()
        if like is not None:
            for k in ("gaze", "heels", "toes", "subset", "part_index", "sub_leg", "sub_arm_l", "sub_arm_r",
                      "sub_foot", "sub_leg_knee"):
                setattr(self, k, getattr(like, k))
            self._prepare_needed()
            return
        ann = json.loads((root / "annotations.json").read_text())["smplx"]
        extra = ann["extra_joint_vertices"]
        self.gaze = tuple(ann["gaze_vertices"])  # back of head, between the eyes
        dom = anchor_w.argmax(1)
        v = self.v_template
        feet = np.array(ann["feet_vertices"])
        # soles: the feet vertices within 3 cm of the lowest one at rest, thinned
        sole = feet[v[feet, 1] < v[feet, 1].min() + 0.03]
        toes = feet[dom[feet] >= 10]
        self.heels = (extra["left_heel"], extra["right_heel"])
        self.toes = (extra["left_big_toe"], extra["right_big_toe"], extra["left_small_toe"], extra["right_small_toe"])
        knees = []
        for k in (4, 5):
            jk = self.J_template[k]
            near = np.nonzero((np.linalg.norm(v - jk, axis=1) < 0.075) & (v[:, 2] > jk[2] + 0.02))[0]
            knees.append(near[:: max(1, len(near) // 24)])
        simplified = np.array(ann["simplified_vertices"])
        parts = {
            "simplified": simplified[::2],
            "sole": sole[:: max(1, len(sole) // 80)],
            "toes": toes[:: max(1, len(toes) // 30)],
            "knee_l": knees[0], "knee_r": knees[1],
            "gaze": np.array(self.gaze),
            "marks": np.array([*self.heels, *self.toes]),
        }
        ids = np.concatenate(list(parts.values()))
        self.subset, inverse = np.unique(ids, return_inverse=True)
        self.part_index = {}
        start = 0
        for name, arr in parts.items():
            self.part_index[name] = inverse[start:start + len(arr)]
            start += len(arr)
        sdom = dom[self.subset]
        x = v[self.subset, 0]
        leg_l = np.isin(sdom, [1, 4, 7, 10])
        leg_r = np.isin(sdom, [2, 5, 8, 11])
        self.sub_leg = (leg_l, leg_r)  # subset vertices of each leg
        self.sub_arm_l = np.isin(sdom, [18, 20]) | ((sdom == 16) & (x > self.J_template[16, 0] + 0.10))
        self.sub_arm_r = np.isin(sdom, [19, 21]) | ((sdom == 17) & (x < self.J_template[17, 0] - 0.10))
        self.sub_foot = (np.isin(sdom, [7, 10]), np.isin(sdom, [8, 11]))
        self.sub_leg_knee = (leg_l & np.isin(np.arange(len(sdom)), self.part_index["knee_l"]),
                             leg_r & np.isin(np.arange(len(sdom)), self.part_index["knee_r"]))
        self._prepare_needed()

    def _prepare_needed(self) -> None:
        """The vertices the solver needs (subset and the interior points' nearest vertices) and, per finger joint,
        which of them it moves with what weight."""
        self.need = np.unique(np.concatenate([self.subset, self.interior_nn]))
        where = np.full(len(self.v_template), -1)
        where[self.need] = np.arange(len(self.need))
        self.need_subset = where[self.subset]
        self.need_nn = where[self.interior_nn]
        self.need_shapedirs = self.shapedirs[self.need].reshape(-1, 10)
        self.finger_rows = {}
        for j in range(25, NUM_JOINTS):
            rows = np.nonzero(self.weights[self.need, j] > 0)[0]
            if len(rows):
                self.finger_rows[j] = (rows, self.weights[self.need[rows], j])

    def _interior(self, spacing: float = 0.02) -> None:
        """Points filling the rest body on a grid (its solid, for the centre of mass), each carried by the skinning
        weights of its nearest surface vertex."""
        import trimesh
        from scipy.spatial import cKDTree

        mesh = trimesh.Trimesh(self.v_template, self.faces, process=False)
        lo, hi = mesh.bounds
        axes = [np.arange(0.0, hi[i] - lo[i], spacing) + lo[i] + spacing / 2 for i in range(3)]
        axes[0] = np.arange(-hi[0] + spacing / 2, hi[0], spacing)  # symmetric about x = 0
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        self.interior = grid[mesh.contains(grid)]
        self.interior_nn = cKDTree(self.v_template).query(self.interior)[1]

    # -- per-sample shaped quantities ---------------------------------------------------------------------------
    def shaped(self, betas: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
        """Shaped rest vertices [B,n,3] (all, or ``ids``)."""
        if ids is None:
            return self.v_template[None] + np.einsum("vcb,nb->nvc", self.shapedirs, betas)
        return self.v_template[ids][None] + np.einsum("vcb,nb->nvc", self.shapedirs[ids], betas)

    def rest_joints(self, betas: np.ndarray) -> np.ndarray:
        return self.J_template[None] + np.einsum("jcb,nb->njc", self.J_shapedirs, betas)


_KITS: dict[str, BodyKit] = {}


def body_kit(gender: str) -> BodyKit:
    if "female" not in _KITS:
        _KITS["female"] = BodyKit("female")
    if gender not in _KITS:
        _KITS[gender] = BodyKit(gender, like=_KITS["female"])
    return _KITS[gender]


# ---------------------------------------------------------------------------------------------------------------
# target and start sampling
# ---------------------------------------------------------------------------------------------------------------

def elevation_band(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reachable elevation (degrees above horizontal) of the wrist->elbow direction for a wrist height h."""
    hs = np.array([0.05, 0.4, 0.8, 1.3, 1.7, 2.0])
    lo = np.array([25.0, 0.0, -35.0, -55.0, -75.0, -85.0])
    hi = np.array([85.0, 75.0, 55.0, 35.0, 10.0, -25.0])
    return np.interp(h, hs, lo), np.interp(h, hs, hi)


def sample_directions(rng: np.random.Generator, h: np.ndarray) -> np.ndarray:
    """Wrist->elbow unit vectors for right-arm reaches at heights h (canonical frame, body facing +z)."""
    lo, hi = elevation_band(h)
    elev = np.deg2rad(rng.uniform(lo, hi))
    # azimuth of the horizontal part, measured from -z (straight back to the body) towards -x (the right side)
    straight = rng.random(len(h)) < 0.5
    az = np.where(straight, rng.normal(0.0, 3.0, len(h)), rng.uniform(-30.0, 55.0, len(h)))
    az = np.deg2rad(az)
    c = np.cos(elev)
    return np.stack([-c * np.sin(az), np.sin(elev), -c * np.cos(az)], 1)


def _style_weights(h: float) -> np.ndarray:
    """Probability of each style in STYLES for a target height."""
    table = {  # height -> weights of stand, stretch, tiptoe, stoop, squat, kneel_one, kneel_two, lunge
        0.05: (0, 0, 0, 3, 3, 3, 2, 1),
        0.4: (0, 0, 0, 3, 3, 3, 2, 2),
        0.7: (1, 0, 0, 3, 2, 2, 1, 2),
        1.0: (4, 0, 0, 2, 0.5, 0.5, 0.2, 1.5),
        1.3: (4, 1, 0, 0.5, 0, 0, 0, 1),
        1.6: (3, 3, 1, 0, 0, 0, 0, 0.5),
        1.9: (0.5, 3, 3, 0, 0, 0, 0, 0),
        2.0: (0, 2, 4, 0, 0, 0, 0, 0),
    }
    hs = np.array(list(table))
    w = np.array([np.interp(h, hs, np.array(list(table.values()))[:, k]) for k in range(len(STYLES))])
    return w / w.sum()


def _u(rng, a, b):
    return float(rng.uniform(a, b))


def _start_pose(rng: np.random.Generator, style: str, arm_style: str, h: float) -> tuple[np.ndarray, dict]:
    """A starting (and prior) pose [22,3] (row 0 global orient) for a style, and the style's flags."""
    p = np.zeros((NUM_BODY, 3))
    flags = {"flat_feet": (1.0, 1.0), "kneel": (0.0, 0.0), "prior": 1.0}

    def set_r(j, v):  # right-side joint j and, given separately, its mirror
        p[j] = v

    def set_l(j, v):
        p[j] = _mirror_side(np.asarray(v, dtype=float))

    spine = [3, 6, 9]
    if style in ("stand", "stretch", "tiptoe"):
        for j in spine:
            p[j] = [_u(rng, -0.12, 0.08), _u(rng, -0.1, 0.1), _u(rng, -0.08, 0.08)]
        for side, js in ((set_r, (2, 5, 8)), (set_l, (1, 4, 7))):
            side(js[0], [_u(rng, -0.15, 0.05), _u(rng, -0.15, 0.15), _u(rng, -0.15, 0.0)])
            side(js[1], [_u(rng, 0.0, 0.15), 0, 0])
            side(js[2], [_u(rng, -0.05, 0.1), 0, 0])
        if style == "tiptoe":
            for j in (7, 8):
                p[j, 0] = _u(rng, 0.45, 0.8)
            for j in (10, 11):
                p[j, 0] = _u(rng, -0.6, -0.35)
            flags["flat_feet"] = (0.0, 0.0)
        if style in ("stretch", "tiptoe"):
            p[14] = [0, _u(rng, -0.1, 0.1), _u(rng, -0.45, -0.2)]
            for j in spine:
                p[j, 0] = _u(rng, -0.15, 0.02)
    elif style == "stoop":
        bend = _u(rng, 0.5, 1.3) if h > 0.4 else _u(rng, 1.0, 1.5)
        knee = _u(rng, 0.0, 0.5)
        p[0, 0] = bend
        for j in spine:
            p[j, 0] = _u(rng, 0.05, 0.3)
        for side, js in ((set_r, (2, 5, 8)), (set_l, (1, 4, 7))):
            side(js[0], [-bend - knee * 0.5 + _u(rng, -0.1, 0.1), _u(rng, -0.1, 0.1), _u(rng, -0.2, 0.0)])
            side(js[1], [knee, 0, 0])
            side(js[2], [-knee * 0.5, 0, 0])
    elif style == "squat":
        depth = _u(rng, 0.6, 1.0)
        heels_up = rng.random() < 0.5
        p[0, 0] = _u(rng, 0.3, 0.8)
        for j in spine:
            p[j, 0] = _u(rng, 0.05, 0.3)
        spread = _u(rng, -0.5, -0.15)
        for side, js in ((set_r, (2, 5, 8, 11)), (set_l, (1, 4, 7, 10))):
            side(js[0], [-2.1 * depth - p[0, 0] * 0.5, _u(rng, -0.3, 0.1), spread])
            side(js[1], [2.3 * depth, 0, 0])
            side(js[2], [(0.3 if heels_up else -0.4) * depth, 0, 0])
            if heels_up:
                side(js[3], [-0.5, 0, 0])
        if heels_up:
            flags["flat_feet"] = (0.0, 0.0)
    elif style in ("kneel_one", "kneel_two"):
        down_right = rng.random() < 0.5
        p[0, 0] = _u(rng, 0.1, 0.6)
        for j in spine:
            p[j, 0] = _u(rng, 0.05, 0.35)
        legs = ((set_r, (2, 5, 8, 11), True), (set_l, (1, 4, 7, 10), False))
        for side, js, is_right in legs:
            down = style == "kneel_two" or is_right == down_right
            if down:
                side(js[0], [-p[0, 0] * 0.9 + _u(rng, -0.3, 0.1), _u(rng, -0.1, 0.1), _u(rng, -0.15, 0.0)])
                side(js[1], [_u(rng, 1.5, 1.8), 0, 0])
                side(js[2], [_u(rng, -0.1, 0.4), 0, 0])
                side(js[3], [_u(rng, -0.8, -0.4), 0, 0])
            else:
                side(js[0], [-1.5 - p[0, 0] * 0.7, _u(rng, -0.1, 0.2), _u(rng, -0.3, 0.0)])
                side(js[1], [_u(rng, 1.4, 1.8), 0, 0])
                side(js[2], [_u(rng, -0.4, -0.1), 0, 0])
        kr = style == "kneel_two" or down_right
        kl = style == "kneel_two" or not down_right
        flags["kneel"] = (float(kl), float(kr))  # (left, right)
        flags["flat_feet"] = (0.0 if kl else 1.0, 0.0 if kr else 1.0)
    elif style == "lunge":
        right_front = rng.random() < 0.5
        p[0, 0] = _u(rng, 0.1, 0.6)
        for j in spine:
            p[j, 0] = _u(rng, 0.0, 0.3)
        for side, js, is_right in ((set_r, (2, 5, 8, 11), True), (set_l, (1, 4, 7, 10), False)):
            if is_right == right_front:
                side(js[0], [-1.0 - p[0, 0], _u(rng, -0.1, 0.1), _u(rng, -0.2, 0.0)])
                side(js[1], [_u(rng, 0.7, 1.3), 0, 0])
                side(js[2], [-0.3, 0, 0])
            else:
                side(js[0], [_u(rng, 0.0, 0.4) - p[0, 0], 0, _u(rng, -0.15, 0.0)])
                side(js[1], [_u(rng, 0.1, 0.6), 0, 0])
                side(js[2], [0.2, 0, 0])
                side(js[3], [-0.4, 0, 0])
        back_right = not right_front
        flags["flat_feet"] = (1.0 if back_right else 0.3, 0.3 if back_right else 1.0)
    # head roughly towards the target: chin down for low targets, up for high ones
    p[12, 0] = _u(rng, -0.1, 0.3) if h < 1.2 else _u(rng, -0.4, 0.0)
    p[15, 0] = _u(rng, -0.1, 0.3) if h < 1.2 else _u(rng, -0.3, 0.0)
    # the reaching (right) arm: forward and roughly towards the target height
    raise_ = np.interp(h, [0.05, 1.0, 1.5, 2.0], [1.3, 0.6, -0.4, -1.3])
    set_r(17, [_u(rng, -0.4, 0.4), _u(rng, 0.6, 1.2), raise_ + _u(rng, -0.2, 0.2)])
    set_r(19, [_u(rng, -0.3, 0.3), _u(rng, 0.1, 0.8), 0])
    set_r(21, [_u(rng, -0.3, 0.3), _u(rng, -0.2, 0.2), _u(rng, -0.3, 0.3)])
    # the other (left) arm's rest style, written as right-side values and mirrored
    if arm_style == "hang":
        arm = ([_u(rng, -0.3, 0.3), _u(rng, -0.2, 0.3), _u(rng, 1.15, 1.4)], [_u(rng, -0.2, 0.2), _u(rng, 0.1, 0.6), 0])
    elif arm_style == "bent":  # hanging, forearm forward in front of the belly
        arm = ([_u(rng, -0.3, 0.2), _u(rng, 0.0, 0.4), _u(rng, 1.15, 1.4)], [_u(rng, -0.3, 0.3), _u(rng, 1.0, 1.7), 0])
    elif arm_style == "forward":
        arm = ([_u(rng, -0.4, 0.4), _u(rng, 0.5, 1.1), _u(rng, 0.6, 1.1)], [_u(rng, -0.3, 0.3), _u(rng, 0.3, 1.2), 0])
    elif arm_style == "balance":
        arm = ([_u(rng, -0.4, 0.4), _u(rng, -0.4, 0.3), _u(rng, 0.5, 0.9)], [_u(rng, -0.3, 0.3), _u(rng, 0.1, 0.7), 0])
    else:  # thigh: hanging forward towards the thigh or knee
        arm = ([_u(rng, -0.3, 0.3), _u(rng, 0.3, 0.8), _u(rng, 1.0, 1.35)], [_u(rng, -0.2, 0.2), _u(rng, 0.1, 0.5), 0])
    set_l(16, arm[0])
    set_l(18, arm[1])
    # where the resting upper arm points in the world (gravity-aware: a hanging arm hangs also when bending over)
    e, a = {"hang": ((70, 88), (0, 90)), "bent": ((70, 88), (0, 90)), "forward": ((35, 65), (60, 100)),
            "thigh": ((60, 80), (50, 90)), "balance": ((25, 50), (-20, 30))}[arm_style]
    e, a = np.deg2rad(_u(rng, *e)), np.deg2rad(_u(rng, *a))
    flags["rest_dir"] = (np.cos(e) * np.cos(a), -np.sin(e), np.cos(e) * np.sin(a))
    set_l(20, [_u(rng, -0.3, 0.3), _u(rng, -0.2, 0.2), _u(rng, -0.2, 0.4)])
    set_l(13, [0, _u(rng, -0.1, 0.1), _u(rng, -0.05, 0.1)])
    return p, flags


@dataclass
class Batch:
    """Candidates (targets x starts) of one solver run; numpy arrays with a leading candidate axis."""

    gender: np.ndarray        # [N] 0 female / 1 male
    betas: np.ndarray         # [N,10]
    height: np.ndarray        # [N]
    direction: np.ndarray     # [N,3]
    start: np.ndarray         # [N,22,3]
    hand_pose: np.ndarray     # [N,90] left then right
    flat_feet: np.ndarray     # [N,2] left, right
    kneel: np.ndarray         # [N,2]
    style: np.ndarray         # [N]
    arm_style: np.ndarray     # [N]
    target: np.ndarray        # [N] target index within the batch
    extension: np.ndarray     # [N] wanted shoulder-wrist distance as a fraction of the arm's length
    rest_dir: np.ndarray      # [N,3] wanted direction of the resting (left) upper arm, shoulder -> elbow


def _relaxed_hand(rng: np.random.Generator, hand_joints: np.ndarray) -> np.ndarray:
    s = rng.uniform(0.15, 0.9)
    long = tuple(np.array([0.35, 0.45, 0.3]) * s * rng.uniform(0.8, 1.2, 3))
    return curl_pose(hand_joints, {"index": long, "middle": tuple(np.array(long) * 1.1),
                                   "ring": tuple(np.array(long) * 1.2), "pinky": tuple(np.array(long) * 1.3),
                                   "thumb": (0.1 * s, 0.2 * s, 0.2 * s)}, adduct=0.3)


def sample_batch(rng: np.random.Generator, cfg: SynthConfig) -> Batch:
    t, k = cfg.targets_per_batch, cfg.starts_per_target
    gender = rng.integers(0, 2, t)
    betas = np.clip(rng.standard_normal((t, 10)), -cfg.betas_clip, cfg.betas_clip)
    height = rng.uniform(*HEIGHT_RANGE, t)
    direction = sample_directions(rng, height)
    extension = rng.uniform(0.55, 0.95, t)
    starts, hands, flat, kneel, style, arm_style, rest_dir = [], [], [], [], [], [], []
    for i in range(t):
        kit = body_kit(GENDERS[gender[i]])
        rj = kit.rest_joints(betas[i:i + 1])[0]
        rh = _relaxed_hand(rng, rj[[R_WRIST, *range(40, 55)]])
        lh = _mirror_side(_relaxed_hand(rng, rj[[R_WRIST, *range(40, 55)]]).reshape(15, 3)).reshape(45)
        w = _style_weights(height[i])
        chosen = rng.choice(len(STYLES), size=k, p=w)
        for s in chosen:
            a = int(rng.integers(len(ARM_STYLES)))
            p, fl = _start_pose(rng, STYLES[s], ARM_STYLES[a], height[i])
            starts.append(p)
            hands.append(np.concatenate([lh, rh]))
            flat.append(fl["flat_feet"])
            kneel.append(fl["kneel"])
            rest_dir.append(fl["rest_dir"])
            style.append(s)
            arm_style.append(a)
    rep = np.repeat(np.arange(t), k)
    return Batch(gender[rep], betas[rep], height[rep], direction[rep], np.array(starts), np.array(hands),
                 np.array(flat, dtype=float), np.array(kneel, dtype=float), np.array(style), np.array(arm_style),
                 rep, extension[rep], np.array(rest_dir))


# ---------------------------------------------------------------------------------------------------------------
# the differentiable body used by the solver
# ---------------------------------------------------------------------------------------------------------------

def _mm3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a @ b for stacks of 3x3 matrices, by broadcasting (faster than bmm for tiny matrices on the CPU)."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(-2)


class SolverBody:
    """Forward kinematics of the 22 body joints and skinning of a vertex subset and of the centre of mass.

    Finger (and jaw/eye) rotations are fixed per candidate, so every vertex is carried by the frames of the 22 body
    joints alone: the part of a vertex moved by fingers is pre-posed into its wrist's rest frame."""

    def __init__(self, batch: Batch, dtype=torch.float32):
        n = len(batch.height)
        self.n = n
        parents = _parents_np()
        sub_n = None
        rest_j = np.zeros((n, NUM_JOINTS, 3))
        pts = None  # [N, S, 3]
        delta = None  # finger displacement, per wrist, in the wrist's rest frame: [N, S, 2, 3]
        com_mu = np.zeros((n, NUM_BODY, 3))
        com_m = np.zeros((n, NUM_BODY))
        for g, gname in enumerate(GENDERS):
            idx = np.nonzero(batch.gender == g)[0]
            if not len(idx):
                continue
            kit = body_kit(gname)
            if sub_n is None:
                sub_n = len(kit.subset)
                pts = np.zeros((n, sub_n, 3))
                delta = np.zeros((n, sub_n, 2, 3))
                self.kit = kit
            betas = batch.betas[idx]
            J = kit.rest_joints(betas)
            rest_j[idx] = J
            ni = len(idx)
            v_need = kit.v_template[kit.need][None] + (betas @ kit.need_shapedirs.T).reshape(ni, -1, 3)
            # fingers: per-joint map of a rest point x -> Q (x - J) + P, in the anchor's rest frame
            full = np.zeros((ni, NUM_JOINTS, 3))
            full[:, 25:55] = batch.hand_pose[idx].reshape(-1, 30, 3)
            rot = axis_angle_to_matrix(full)
            Q = np.tile(np.eye(3), (ni, NUM_JOINTS, 1, 1))
            P = J.copy()
            for j in range(NUM_BODY, NUM_JOINTS):
                pj = parents[j]
                if pj < NUM_BODY:
                    Q[:, j] = rot[:, j]
                    P[:, j] = J[:, j]
                else:
                    Q[:, j] = Q[:, pj] @ rot[:, j]
                    P[:, j] = np.einsum("bij,bj->bi", Q[:, pj], J[:, j] - J[:, pj]) + P[:, pj]
            # the finger-moved part of each vertex, in its wrist's rest frame (left wrist 0, right wrist 1)
            disp = np.zeros((ni, len(kit.need), 2, 3))
            for j, (rows, wj) in kit.finger_rows.items():
                vr = v_need[:, rows]
                mapped = (vr - J[:, j:j + 1]) @ Q[:, j].transpose(0, 2, 1) + P[:, j:j + 1]
                disp[:, rows, int(ANCHORS[j] == R_WRIST)] += wj[None, :, None] * (mapped - vr)
            delta[idx] = disp[:, kit.need_subset]
            pts[idx] = v_need[:, kit.need_subset]
            # centre of mass: the interior grid points, carried like their nearest surface vertex
            nn = kit.need_nn
            ipos = (kit.interior[None] + (v_need[:, nn] - kit.v_template[kit.interior_nn][None])
                    + disp[:, nn].sum(2))
            iw = kit.anchor_weights[kit.interior_nn]
            mu = iw.T[None] @ ipos
            m = np.broadcast_to(iw.sum(0), (ni, NUM_BODY)).copy()
            com_mu[idx], com_m[idx] = mu, m
        kit = self.kit
        t = lambda x: torch.as_tensor(x, dtype=dtype)  # noqa: E731
        self.J = t(rest_j[:, :NUM_BODY])
        self.pts = t(pts)
        # only hand vertices carry a finger displacement
        self.hand_rows = torch.as_tensor(np.nonzero(np.abs(delta).max((0, 2, 3)) > 0)[0])
        self.delta = t(delta[:, self.hand_rows.numpy()])  # [N,H,2,3]
        self.W = t(kit.anchor_weights[kit.subset])  # [S,22]
        self.com_mu = t(com_mu)
        self.com_m = t(com_m)
        self.mass = self.com_m.sum(1)
        # exact minus lumped centre of mass, refreshed by the solver from full smplx meshes now and then
        self.com_offset = torch.zeros(n, 3, dtype=dtype)
        self.parents = [int(p) for p in parents[:NUM_BODY]]
        # depth levels for batched forward kinematics
        depth = np.zeros(NUM_BODY, dtype=int)
        for j in range(1, NUM_BODY):
            depth[j] = depth[self.parents[j]] + 1
        self.levels = [np.nonzero(depth == d)[0] for d in range(1, depth.max() + 1)]
        self.offsets = self.J[:, 1:] - self.J[:, [self.parents[j] for j in range(1, NUM_BODY)]]

    def forward(self, go: torch.Tensor, bp: torch.Tensor, tr: torch.Tensor):
        """Joint frames (rotations [N,22,3,3], positions [N,22,3]), subset vertices [N,S,3], centre of mass [N,3]."""
        rot = axis_angle_to_matrix(torch.cat([go[:, None], bp], 1))  # [N,22,3,3]
        n = go.shape[0]
        rg = [None] * NUM_BODY
        pos = [None] * NUM_BODY
        rg[0] = rot[:, 0]
        pos[0] = self.J[:, 0] + tr
        for j in range(1, NUM_BODY):
            p = self.parents[j]
            rg[j] = _mm3(rg[p], rot[:, j])
            pos[j] = pos[p] + (rg[p] * self.offsets[:, j - 1, None, :]).sum(-1)
        R = torch.stack(rg, 1)
        T = torch.stack(pos, 1)
        tvec = T - (R * self.J[:, :, None, :]).sum(-1)  # x_posed = R x_rest + tvec
        # x_posed = sum_k x_k * R^T[k] + t: blend the rows of [R^T; t] by the skinning weights
        G = torch.cat([R.transpose(-1, -2), tvec[:, :, None]], 2).reshape(n, NUM_BODY, 12)
        M = torch.einsum("sa,nac->nsc", self.W, G).reshape(n, -1, 4, 3)
        p = self.pts
        verts = p[..., 0:1] * M[:, :, 0] + p[..., 1:2] * M[:, :, 1] + p[..., 2:3] * M[:, :, 2] + M[:, :, 3]
        if len(self.hand_rows):
            rw = R[:, [20, 21]]  # [N,2,3,3]
            dh = self.delta  # [N,H,2,3]
            moved = (rw[:, None] * dh[..., None, :]).sum(-1).sum(2)  # [N,H,3]
            verts = verts.index_add(1, self.hand_rows, moved)
        mu = self.com_mu
        com = ((R * mu[:, :, None, :]).sum(-1) + tvec * self.com_m[..., None]).sum(1) / self.mass[:, None]
        com = com + self.com_offset
        return R, T, verts, com


# ---------------------------------------------------------------------------------------------------------------
# losses
# ---------------------------------------------------------------------------------------------------------------

def _capsule_penalty(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Sum over points of the squared depth inside the capsule a-b (points [N,P,3]; a, b [N,C,3]; radius [N,C])."""
    ab = b - a
    ap = points[:, :, None] - a[:, None]
    tpar = ((ap * ab[:, None]).sum(-1) / (ab * ab).sum(-1)[:, None].clamp_min(1e-9)).clamp(0, 1)
    d = (ap - tpar[..., None] * ab[:, None]).norm(dim=-1)
    return torch.relu(radius[:, None] - d).pow(2).sum((1, 2))


def _softmin(x: torch.Tensor, tau: float = 0.005) -> torch.Tensor:
    return -tau * torch.logsumexp(-x / tau, dim=-1)


class Solver:
    """Batched inverse kinematics for one :class:`Batch`."""

    def __init__(self, batch: Batch, cfg: SynthConfig):
        self.b = batch
        self.cfg = cfg
        self.body = SolverBody(batch)
        kit = self.body.kit
        f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
        self.target = torch.zeros(len(batch.height), 3)
        self.target[:, 1] = f(batch.height)
        self.dir = f(batch.direction)
        lo, hi = joint_limits()
        self.lo, self.hi = f(np.nan_to_num(lo[1:], neginf=-10)), f(np.nan_to_num(hi[1:], posinf=10))
        self.start = f(batch.start)
        self.flat = f(batch.flat_feet)
        self.kneel = f(batch.kneel)
        sub_pos = {int(v): i for i, v in enumerate(kit.subset)}
        marks = [sub_pos[kit.gaze[0]], sub_pos[kit.gaze[1]], *(sub_pos[h] for h in kit.heels),
                 *(sub_pos[t] for t in kit.toes[:2])]  # back of head, between eyes, heels l/r, toes l/r
        groups = {"foot_l": kit.sub_foot[0], "foot_r": kit.sub_foot[1], "knee_l": kit.sub_leg_knee[0],
                  "knee_r": kit.sub_leg_knee[1], "leg_l": kit.sub_leg[0], "leg_r": kit.sub_leg[1],
                  "arm_l": kit.sub_arm_l, "arm_r": kit.sub_arm_r}
        idx, self.slices, start = [], {}, 0
        for name, m in groups.items():
            ids = np.nonzero(m)[0]
            idx.append(ids)
            self.slices[name] = slice(start, start + len(ids))
            start += len(ids)
        idx.append(np.array(marks))
        self.slices["marks"] = slice(start, start + len(marks))
        self.gather = torch.as_tensor(np.concatenate(idx))
        # per-joint prior weights of the style pose (spine, hips and knees carry the style)
        wp = np.full((NUM_BODY - 1, 3), 0.3)
        for j in (1, 2, 4, 5):
            wp[j - 1] = 1.0
        for j in (3, 6, 9):
            wp[j - 1] = 1.0
        for j in (16, 18, 13, 20):  # the resting arm keeps its style (own term, see losses)
            wp[j - 1] = 0.0
        self.rest_arm = torch.tensor([13, 18, 20]) - 1
        for j in (17, 19, 14):  # the reaching arm is free
            wp[j - 1] = 0.05
        self.prior_w = f(wp)
        self.floor_offset = torch.zeros(len(batch.height), 3)  # full-mesh lowest vertex minus the subset's
        self.ext = f(batch.extension)
        self.rest_dir = f(batch.rest_dir)
        J = self.body.J
        self.arm_len = (J[:, R_SHOULDER] - J[:, R_ELBOW]).norm(dim=1) + (J[:, R_ELBOW] - J[:, R_WRIST]).norm(dim=1)
        # capsule radii from the rest body (torso, legs, head)
        self._capsule_setup()

    def _capsule_setup(self):
        J = self.body.J
        n = J.shape[0]
        # torso capsules: spine chain, plus a left and a right side column (hip level to below the armpit)
        self.torso_r = torch.tensor([0.10, 0.10, 0.10, 0.085, 0.08, 0.08]).expand(n, -1)
        self.thigh_r = torch.tensor(0.065).expand(n, 2)
        self.head_r = torch.tensor(0.09).expand(n, 1)

    def _capsules(self, T: torch.Tensor):
        pel, s1, s2, s3, neck = T[:, 0], T[:, 3], T[:, 6], T[:, 9], T[:, 12]
        hl, hr, sl, sr = T[:, 1], T[:, 2], T[:, 16], T[:, 17]
        sidel_a = hl * 0.6 + pel * 0.4
        sider_a = hr * 0.6 + pel * 0.4
        sidel_b = sl * 0.35 + s3 * 0.65 + (s2 - s3) * 0.25
        sider_b = sr * 0.35 + s3 * 0.65 + (s2 - s3) * 0.25
        a = torch.stack([pel, s1, s2, s3 * 0.5 + s2 * 0.5, sidel_a, sider_a], 1)
        b = torch.stack([s1, s2, s3 * 0.5 + s2 * 0.5, s3 * 0.7 + neck * 0.3, sidel_b, sider_b], 1)
        return a, b

    def losses(self, go, bp, tr, it_frac: float):
        R, T, v, com = self.body.forward(go, bp, tr)
        L = {}
        wrist, elbow = T[:, R_WRIST], T[:, R_ELBOW]
        L["wrist"] = (wrist - self.target).pow(2).sum(1)
        d = elbow - wrist
        d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-9)
        L["dir"] = (d - self.dir).pow(2).sum(1)
        L["facing"] = R[:, 0, 0, 2].pow(2) + torch.relu(-R[:, 0, 2, 2])
        v = v + self.floor_offset[:, None]
        y = v[..., 1]
        L["below"] = torch.relu(-y).pow(2).sum(1)
        g = v[:, self.gather]
        sl = self.slices
        gy = g[..., 1]
        foot_min = torch.stack([_softmin(gy[:, sl["foot_l"]]), _softmin(gy[:, sl["foot_r"]])], 1)
        L["feet"] = foot_min.pow(2).sum(1)
        knee_min = torch.stack([_softmin(gy[:, sl["knee_l"]]), _softmin(gy[:, sl["knee_r"]])], 1)
        L["kneel"] = (self.kneel * knee_min.pow(2)).sum(1)
        mk = g[:, sl["marks"]]
        L["flat"] = (self.flat * (mk[:, 2:4, 1].pow(2) + mk[:, 4:6, 1].pow(2))).sum(1)
        # balance: the centre of mass near the segment between the two legs' support centres
        cs = []
        for name in ("leg_l", "leg_r"):
            lv = g[:, sl[name]]
            ly = lv[..., 1]
            w = torch.exp(-torch.relu(ly) / 0.01) * (ly < 0.04)
            cs.append((w[..., None] * lv).sum(1) / w.sum(1, keepdim=True).clamp_min(1e-6))
        c0, c1 = cs[0][:, [0, 2]], cs[1][:, [0, 2]]
        cxz = com[:, [0, 2]]
        seg = c1 - c0
        tpar = (((cxz - c0) * seg).sum(1) / (seg * seg).sum(1).clamp_min(1e-9)).clamp(0, 1)
        off = (cxz - c0 - tpar[:, None] * seg).norm(dim=1)
        L["balance"] = torch.relu(off - 0.015).pow(2)
        # limits
        L["limits"] = (torch.relu(self.lo - bp).pow(2) + torch.relu(bp - self.hi).pow(2)).sum((1, 2))
        # gaze
        gz = mk[:, 1] - mk[:, 0]
        gz = gz / gz.norm(dim=1, keepdim=True).clamp_min(1e-9)
        to = self.target - mk[:, 1]
        to = to / to.norm(dim=1, keepdim=True).clamp_min(1e-9)
        L["gaze"] = 1.0 - (gz * to).sum(1)
        # collisions: arm points against torso, thigh and head capsules; each leg against the other thigh
        a, b = self._capsules(T)
        head_c = T[:, 15] + 0.08 * R[:, 15, :, 1]
        a = torch.cat([a, T[:, [1, 2]], head_c[:, None]], 1)
        b = torch.cat([b, T[:, [4, 5]], head_c[:, None] + 1e-4], 1)
        r = torch.cat([self.torso_r, self.thigh_r, self.head_r], 1)
        arms = g[:, sl["arm_l"].start:sl["arm_r"].stop]
        coll = _capsule_penalty(arms, a, b, r)
        leg_r = self.thigh_r[:, :1].expand(-1, 2) * torch.tensor([0.9, 0.6])
        coll = coll + _capsule_penalty(g[:, sl["leg_l"]], T[:, [2, 5]], T[:, [5, 8]], leg_r)
        coll = coll + _capsule_penalty(g[:, sl["leg_r"]], T[:, [1, 4]], T[:, [4, 7]], leg_r)
        L["collision"] = coll
        L["prior"] = (self.prior_w * (bp - self.start[:, 1:]).pow(2)).sum((1, 2))
        L["rest_arm"] = (bp[:, self.rest_arm] - self.start[:, 1:][:, self.rest_arm]).pow(2).sum((1, 2))
        ua = T[:, L_ELBOW] - T[:, L_SHOULDER]
        ua = ua / ua.norm(dim=1, keepdim=True).clamp_min(1e-9)
        L["rest_dir"] = (ua - self.rest_dir).pow(2).sum(1)
        reach = (T[:, R_SHOULDER] - wrist).norm(dim=1) / self.arm_len
        L["extension"] = (reach - self.ext).pow(2)
        L["stance"] = (torch.relu((T[:, 7] - T[:, 8])[:, [0, 2]].norm(dim=1) - 0.5).pow(2)
                       + torch.relu(0.12 - (T[:, 7, 0] - T[:, 8, 0])).pow(2)
                       + torch.relu(0.12 - (T[:, 4, 0] - T[:, 5, 0])).pow(2))  # feet and knees stay apart
        L["smooth"] = bp.pow(2).sum((1, 2))
        anneal = 1.0 - 0.8 * it_frac
        weights = {"wrist": 10000.0, "dir": 600.0, "facing": 2000.0, "below": 3000.0, "feet": 3000.0, "kneel": 1500.0,
                   "flat": 800.0 * anneal, "balance": 10000.0, "limits": 1000.0, "gaze": 2.0, "collision": 3000.0,
                   "prior": 0.5 * anneal, "smooth": 0.02,
                   "rest_arm": 10.0, "extension": 100.0, "stance": 1000.0, "rest_dir": 30.0}
        total = sum(weights[k] * L[k] for k in L)
        return total, L, (R, T, v, com)

    def initial(self):
        """Start parameters: the style pose, translated so the wrist is over the target and the feet on the floor."""
        go = self.start[:, 0].clone()
        bp = self.start[:, 1:].clone()
        tr = torch.zeros_like(go)
        with torch.no_grad():
            _, T, v, _ = self.body.forward(go, bp, tr)
            tr[:, 0] = -T[:, R_WRIST, 0]
            tr[:, 2] = -T[:, R_WRIST, 2]
            tr[:, 1] = -v[..., 1].min(1).values
        return go, bp, tr

    def refresh_com(self, go, bp, tr) -> None:
        """Set the centre-of-mass correction to (volume centroid of the full smplx mesh) - (lumped estimate)."""
        body = self.body
        body.com_offset.zero_()
        with torch.no_grad():
            _, _, sub, lumped = body.forward(go, bp, tr)
        n = len(go)
        fp = np.zeros((n, 165))
        fp[:, :3] = go.numpy()
        fp[:, 3:66] = bp.numpy().reshape(n, 63)
        fp[:, 75:] = self.b.hand_pose
        for g, gname in enumerate(GENDERS):
            idx = np.nonzero(self.b.gender == g)[0]
            if len(idx):
                verts, _ = pose_smplx(gname, fp[idx], tr.numpy()[idx], self.b.betas[idx])
                exact = volume_centroid(verts, body_kit(gname).faces)
                body.com_offset[idx] = torch.as_tensor(exact, dtype=body.com_offset.dtype) - lumped[idx]
                low = torch.as_tensor(verts[..., 1].min(1), dtype=sub.dtype)
                self.floor_offset[idx, 1] = low - sub[idx, :, 1].min(1).values  # <= 0: the subset misses it

    def solve(self, iterations: int | None = None, callback: Callable | None = None):
        iterations = iterations or self.cfg.iterations
        go, bp, tr = (x.clone().requires_grad_(True) for x in self.initial())
        opt = torch.optim.Adam([go, bp, tr], lr=self.cfg.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iterations, eta_min=self.cfg.lr * 0.05)
        refresh = {int(iterations * f) for f in self.cfg.com_refresh}
        for it in range(iterations):
            if it in refresh:
                self.refresh_com(go.detach(), bp.detach(), tr.detach())
            opt.zero_grad(set_to_none=True)
            total, _, _ = self.losses(go, bp, tr, it / max(1, iterations - 1))
            total.sum().backward()
            opt.step()
            sched.step()
            if callback is not None:
                callback(it)
        with torch.no_grad():
            total, L, _ = self.losses(go, bp, tr, 1.0)
        return go.detach(), bp.detach(), tr.detach(), total, L


# ---------------------------------------------------------------------------------------------------------------
# exact verification with the smplx library
# ---------------------------------------------------------------------------------------------------------------

_SMPLX: dict[tuple[str, int], object] = {}


def smplx_model(gender: str, batch_size: int = 1):
    """The stand-in SMPL-X of a gender from the smplx library (the independent reference the records are checked on)."""
    import smplx

    key = (gender, 1)
    if key not in _SMPLX:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _SMPLX[key] = smplx.create(str(body_assets.STANDIN_DIR), model_type="smplx", gender=gender,
                                       num_betas=10, ext="npz", use_pca=False, flat_hand_mean=True,
                                       batch_size=1)
    model = _SMPLX[key]
    model.batch_size = batch_size  # its static landmark arrays follow this; every other input is given
    return model


def pose_smplx(gender: str, fullpose: np.ndarray, transl: np.ndarray, betas: np.ndarray):
    """Vertices [B,V,3] and the 55 joints [B,55,3] (float64 numpy) of stored parameters, posed by smplx."""
    n = len(fullpose)
    if n > 128:
        parts = [pose_smplx(gender, fullpose[i:i + 128], transl[i:i + 128], betas[i:i + 128])
                 for i in range(0, n, 128)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    fp = torch.as_tensor(np.asarray(fullpose), dtype=torch.float32)
    model = smplx_model(gender, n)
    with torch.no_grad():
        out = model(betas=torch.as_tensor(betas, dtype=torch.float32), global_orient=fp[:, :3],
                    body_pose=fp[:, 3:66], jaw_pose=fp[:, 66:69], leye_pose=fp[:, 69:72], reye_pose=fp[:, 72:75],
                    left_hand_pose=fp[:, 75:120], right_hand_pose=fp[:, 120:165],
                    transl=torch.as_tensor(transl, dtype=torch.float32), expression=torch.zeros(n, 10))
    return out.vertices.double().numpy(), out.joints[:, :NUM_JOINTS].double().numpy()


def volume_centroid(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Centre of mass [B,3] of closed meshes of uniform density (signed tetrahedra from the origin)."""
    v = torch.as_tensor(np.asarray(verts), dtype=torch.float64)
    f = torch.as_tensor(faces)
    a, b, c = v[:, f[:, 0]], v[:, f[:, 1]], v[:, f[:, 2]]
    vol = (a * torch.linalg.cross(b, c, dim=-1)).sum(-1)  # six times the signed volumes
    cen = torch.einsum("bf,bfc->bc", vol, a + b + c) / (4.0 * vol.sum(1, keepdim=True))
    return cen.numpy()


def support_margin(verts: np.ndarray, com: np.ndarray, contact_m: float = 0.015) -> np.ndarray:
    """How far (m) the centre of mass's floor projection lies inside the convex hull of the floor contacts (the
    vertices within ``contact_m`` of the lowest one, in the x-z plane); negative outside. [B]."""
    out = np.empty(len(verts))
    for i in range(len(verts)):
        y = verts[i, :, 1]
        pts = verts[i, y < y.min() + contact_m][:, [0, 2]]
        out[i] = _hull_margin(pts, com[i, [0, 2]])
    return out


def _hull_margin(pts: np.ndarray, q: np.ndarray) -> float:
    """Signed distance of q inside the convex hull of 2D points (negative outside)."""
    from scipy.spatial import ConvexHull, QhullError

    if len(pts) < 3:
        return -float(np.min(np.linalg.norm(pts - q, axis=1))) if len(pts) else -np.inf
    try:
        hull = ConvexHull(pts)
    except QhullError:  # degenerate (collinear) contacts: no area to stand on
        return -float(np.min(np.linalg.norm(pts - q, axis=1)))
    s = hull.equations[:, :2] @ q + hull.equations[:, 2]  # unit outward normals: signed distances to the edges
    if np.all(s <= 0):
        return float(-s.max())
    e0 = pts[hull.simplices[:, 0]]
    e = pts[hull.simplices[:, 1]] - e0
    t = np.clip(((q - e0) * e).sum(1) / (e * e).sum(1), 0, 1)
    return -float(np.min(np.linalg.norm(q - (e0 + t[:, None] * e), axis=1)))


def canonicalise(gender: str, fullpose: np.ndarray, transl: np.ndarray, betas: np.ndarray, side: int = 0):
    """The canonical frame of the notes (§2.3, §2.5): yaw the body about the vertical axis through the reaching
    wrist so the root's local z axis projects onto +z, put the wrist at x = z = 0 and the lowest vertex at y = 0.

    Returns (fullpose, transl, vertices, joints) of the canonical body (one smplx pass; the rigid motion is applied
    to the posed vertices, which is exact)."""
    from service.core.rotations import matrix_to_axis_angle

    fullpose = np.array(fullpose, dtype=np.float64)
    transl = np.array(transl, dtype=np.float64)
    j0 = body_kit(gender).rest_joints(betas)[:, 0]
    wrist_id = R_WRIST if side == 0 else L_WRIST
    verts, joints = pose_smplx(gender, fullpose, transl, betas)
    R = axis_angle_to_matrix(fullpose[:, :3])
    fz = R[:, :, 2]
    yaw = np.arctan2(fz[:, 0], fz[:, 2])  # rotate by -yaw about y
    c, s = np.cos(-yaw), np.sin(-yaw)
    Ry = np.zeros((len(yaw), 3, 3))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = c, s, 1.0, -s, c
    w = joints[:, wrist_id][:, None]
    fullpose[:, :3] = matrix_to_axis_angle(Ry @ R)
    transl = np.einsum("bij,bj->bi", Ry, transl + j0 - w[:, 0]) + w[:, 0] - j0
    verts = (verts - w) @ Ry.transpose(0, 2, 1) + w
    joints = (joints - w) @ Ry.transpose(0, 2, 1) + w
    shift = np.zeros_like(transl)
    shift[:, 0] = -joints[:, wrist_id, 0]
    shift[:, 2] = -joints[:, wrist_id, 2]
    shift[:, 1] = -verts[..., 1].min(1)
    return fullpose, transl + shift, verts + shift[:, None], joints + shift[:, None]


def mirror_records(rec: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Left reaches from right ones (notes §2.5): M·R·M per joint, slots swapped, transl.x and x-vectors negated."""
    out = {k: np.array(v, copy=True) for k, v in rec.items()}
    out["fullpose"] = mirror_full_pose(rec["fullpose"]).astype(rec["fullpose"].dtype)
    for k in ("transl", "transl_rel", "wrist", "direction", "target_direction"):
        out[k][:, 0] = -rec[k][:, 0]
    out["grasp_type"] = 1 - rec["grasp_type"]
    out["condition"] = make_condition(out["height"], out["direction"], out["betas"], out["grasp_type"])
    return out


def make_condition(height, direction, betas, grasp_type) -> np.ndarray:
    """CReach's 15 decoder conditions in the notes' order (§1.3): height, direction, betas, grasp type."""
    return np.concatenate([np.asarray(height)[:, None], direction, betas, np.asarray(grasp_type)[:, None]],
                          1).astype(np.float32)


def _limit_excess(bp: np.ndarray) -> np.ndarray:
    lo, hi = joint_limits()
    bp = bp.reshape(-1, NUM_BODY - 1, 3)
    return np.maximum(np.maximum(lo[1:] - bp, bp - hi[1:]), 0).max((1, 2))


def _torso_clearance(verts: np.ndarray, joints: np.ndarray, kit: BodyKit) -> np.ndarray:
    """Deepest intrusion (m) of arm vertices into the torso capsules (shrunk body), [B]; 0 when clear."""
    sub = kit.subset
    arms = np.nonzero(kit.sub_arm_l | kit.sub_arm_r)[0]
    pts = torch.as_tensor(verts[:, sub[arms]])
    T = torch.as_tensor(joints[:, :NUM_BODY])
    s = Solver.__new__(Solver)
    a, b = Solver._capsules(s, T)
    r = torch.tensor([0.10, 0.10, 0.10, 0.085, 0.08, 0.08], dtype=pts.dtype).expand(len(pts), -1) - 0.02
    ab = b - a
    ap = pts[:, :, None] - a[:, None]
    tpar = ((ap * ab[:, None]).sum(-1) / (ab * ab).sum(-1)[:, None].clamp_min(1e-9)).clamp(0, 1)
    d = (ap - tpar[..., None] * ab[:, None]).norm(dim=-1)
    return torch.relu(r[:, None] - d).amax((1, 2)).numpy()


# ---------------------------------------------------------------------------------------------------------------
# one batch, end to end
# ---------------------------------------------------------------------------------------------------------------

def synthesise_batch(rng: np.random.Generator, cfg: SynthConfig, target_offset: int = 0,
                     callback: Callable | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Sample, solve, verify, select and mirror one batch. Returns (records, stats); records hold right reaches
    then their mirrors."""
    t0 = time.perf_counter()
    batch = sample_batch(rng, cfg)
    solver = Solver(batch, cfg)
    go, bp, tr, total, L = solver.solve(callback=callback)
    t_solve = time.perf_counter() - t0
    n = len(batch.height)
    fullpose = np.zeros((n, 165))
    fullpose[:, :3] = go.double().numpy()
    fullpose[:, 3:66] = bp.double().numpy().reshape(n, 63)
    fullpose[:, 75:165] = batch.hand_pose
    transl = tr.double().numpy()
    ok = np.zeros(n, dtype=bool)
    metrics = {k: np.full(n, np.nan) for k in ("wrist_error", "direction_error_deg", "com_margin", "gaze_error_deg",
                                               "limit_excess", "torso", "height", "wrist_x", "wrist_z",
                                               "kneel_gap")}
    dirs = np.zeros((n, 3))
    # only candidates the solver's own (exact-skinning) figures call close are posed and checked with smplx
    pre = ((L["wrist"].sqrt().numpy() <= 1.5 * cfg.wrist_tol_m)
           & (L["dir"].numpy() <= (2 * math.sin(math.radians(1.5 * cfg.direction_tol_deg) / 2)) ** 2))
    for g, gname in enumerate(GENDERS):
        idx = np.nonzero((batch.gender == g) & pre)[0]
        if not len(idx):
            continue
        kit = body_kit(gname)
        fp, tl, verts, joints = canonicalise(gname, fullpose[idx], transl[idx], batch.betas[idx])
        fullpose[idx], transl[idx] = fp, tl
        w, e = joints[:, R_WRIST], joints[:, R_ELBOW]
        tgt = np.zeros_like(w)
        tgt[:, 1] = batch.height[idx]
        metrics["wrist_error"][idx] = np.linalg.norm(w - tgt, axis=1)
        metrics["height"][idx] = w[:, 1]
        metrics["wrist_x"][idx], metrics["wrist_z"][idx] = w[:, 0], w[:, 2]
        d = (e - w) / np.linalg.norm(e - w, axis=1, keepdims=True)
        dirs[idx] = d
        metrics["direction_error_deg"][idx] = np.degrees(np.arccos(np.clip((d * batch.direction[idx]).sum(1), -1,
                                                                           1)))
        com = volume_centroid(verts, kit.faces)
        metrics["com_margin"][idx] = support_margin(verts, com, cfg.floor_contact_m)
        gz = verts[:, kit.gaze[1]] - verts[:, kit.gaze[0]]
        to = tgt - verts[:, kit.gaze[1]]
        cosg = (gz * to).sum(1) / np.linalg.norm(gz, axis=1) / np.linalg.norm(to, axis=1)
        metrics["gaze_error_deg"][idx] = np.degrees(np.arccos(np.clip(cosg, -1, 1)))
        metrics["limit_excess"][idx] = _limit_excess(fp[:, 3:66])
        metrics["torso"][idx] = _torso_clearance(verts, joints, kit)
        knee_y = np.stack([verts[:, kit.subset[kit.part_index[k]], 1].min(1) for k in ("knee_l", "knee_r")], 1)
        metrics["kneel_gap"][idx] = (np.where(batch.kneel[idx] > 0, knee_y, 0.0)).max(1)
    checks = {
        "wrist": metrics["wrist_error"] <= cfg.wrist_tol_m,
        "direction": metrics["direction_error_deg"] <= cfg.direction_tol_deg,
        "balance": metrics["com_margin"] >= cfg.com_margin_m,
        "gaze": metrics["gaze_error_deg"] <= cfg.gaze_tol_deg,
        "limits": metrics["limit_excess"] <= cfg.limit_tol_rad,
        "torso": metrics["torso"] <= cfg.torso_clearance_m,
        "kneel": (metrics["kneel_gap"] <= cfg.kneel_contact_m) | (not cfg.require_kneel_contact),
    }
    ok = np.logical_and.reduce(list(checks.values()))
    # keep the best few passing starts per target, distinct styles first
    score = total.double().numpy()
    keep = []
    for t in np.unique(batch.target):
        cand = np.nonzero((batch.target == t) & ok)[0]
        cand = cand[np.argsort(score[cand], kind="stable")]
        chosen, seen = [], set()
        for c in cand:
            if batch.style[c] not in seen:
                chosen.append(c)
                seen.add(batch.style[c])
        for c in cand:
            if c not in chosen:
                chosen.append(c)
        keep.extend(chosen[: cfg.keep_per_target])
    keep = np.array(sorted(keep), dtype=int)
    wrist = np.stack([metrics["wrist_x"], metrics["height"], metrics["wrist_z"]], 1)
    rec = {
        "fullpose": fullpose[keep].astype(np.float32),
        "transl": transl[keep].astype(np.float32),
        "transl_rel": (transl[keep] - wrist[keep]).astype(np.float32),
        "wrist": wrist[keep].astype(np.float32),
        "height": metrics["height"][keep].astype(np.float32),
        "direction": dirs[keep].astype(np.float32),
        "betas": batch.betas[keep].astype(np.float32),
        "gender": batch.gender[keep].astype(np.int8),
        "grasp_type": np.zeros(len(keep), dtype=np.int8),
        "target_height": batch.height[keep].astype(np.float32),
        "target_direction": batch.direction[keep].astype(np.float32),
        "wrist_error": metrics["wrist_error"][keep].astype(np.float32),
        "direction_error_deg": metrics["direction_error_deg"][keep].astype(np.float32),
        "com_margin": metrics["com_margin"][keep].astype(np.float32),
        "gaze_error_deg": metrics["gaze_error_deg"][keep].astype(np.float32),
        "style": batch.style[keep].astype(np.int8),
        "arm_style": batch.arm_style[keep].astype(np.int8),
        "target_id": (batch.target[keep] + target_offset).astype(np.int64),
        "reach_id": (keep + target_offset * cfg.starts_per_target).astype(np.int64),
    }
    rec["condition"] = make_condition(rec["height"], rec["direction"], rec["betas"], rec["grasp_type"])
    left = mirror_records(rec)
    both = {k: np.concatenate([rec[k], left[k]]) for k in RECORD_FIELDS}
    fails = {"solver": int((~pre).sum()), **{k: int((pre & ~v).sum()) for k, v in checks.items()}}
    stats = {
        "metrics": metrics, "checks": checks, "pre": pre, "style_of": batch.style,
        "candidates": n, "passed": int(ok.sum()), "kept_right": len(keep), "targets": cfg.targets_per_batch,
        "targets_with_reach": len(np.unique(batch.target[keep])), "fail_counts": fails,
        "solve_s": t_solve, "total_s": time.perf_counter() - t0,
        "passed_by_style": {s: int((ok & (batch.style == i)).sum()) for i, s in enumerate(STYLES)},
        "tried_by_style": {s: int((batch.style == i).sum()) for i, s in enumerate(STYLES)},
        "targets_by_band": np.bincount(height_band(batch.height[::cfg.starts_per_target]),
                                       minlength=len(HEIGHT_BANDS)).tolist(),
        "targets_reached_by_band": np.bincount(height_band(batch.height[np.unique(batch.target[keep]) *
                                                                        cfg.starts_per_target]),
                                               minlength=len(HEIGHT_BANDS)).tolist() if len(keep) else
        [0] * len(HEIGHT_BANDS),
    }
    return both, stats


# ---------------------------------------------------------------------------------------------------------------
# datasets: shards, splits and the manifest
# ---------------------------------------------------------------------------------------------------------------

SPLITS = (("train", 0.9), ("val", 0.05), ("test", 0.05))


def split_of(seed: int, target_id: np.ndarray) -> np.ndarray:
    """Split index per target (all records of a target, kept starts and mirrors, share a split): a hash."""
    out = np.empty(len(target_id), dtype=np.int64)
    edges = np.cumsum([f for _, f in SPLITS])
    for i, t in enumerate(np.asarray(target_id)):
        h = hashlib.blake2b(f"{seed}:{int(t)}".encode(), digest_size=8).digest()
        u = int.from_bytes(h, "little") / 2**64
        out[i] = int(np.searchsorted(edges, u, side="right"))
    return np.minimum(out, len(SPLITS) - 1)


@dataclass
class _ShardWriter:
    out: Path
    split: str
    shard_size: int
    buffer: dict = field(default_factory=dict)
    files: list = field(default_factory=list)
    count: int = 0

    def add(self, rec: dict[str, np.ndarray]) -> None:
        for k in RECORD_FIELDS:
            self.buffer.setdefault(k, []).append(rec[k])
        self.count += len(rec["height"])
        while self._buffered() >= self.shard_size:
            self._flush(self.shard_size)

    def _buffered(self) -> int:
        return sum(len(x) for x in self.buffer.get("height", []))

    def _flush(self, n: int | None = None) -> None:
        if not self._buffered():
            return
        data = {k: np.concatenate(v) for k, v in self.buffer.items()}
        n = n or len(data["height"])
        path = self.out / self.split / f"{self.split}_{len(self.files):04d}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **{k: v[:n] for k, v in data.items()})
        self.files.append({"file": str(path.relative_to(self.out)), "records": n})
        self.buffer = {k: [v[n:]] for k, v in data.items()}

    def close(self) -> None:
        self._flush()


def generate(count: int, out: Path, seed: int = 0, cfg: SynthConfig | None = None, shard_size: int = 8000,
             time_limit_s: float | None = None, progress: bool = True, command: str | None = None,
             max_batches: int | None = None) -> dict:
    """Generate at least ``count`` bodies (right reaches and their mirrors; stops early at ``time_limit_s``),
    write shards per split and ``manifest.json`` into ``out``; returns the manifest."""
    from tqdm import tqdm

    cfg = cfg or SynthConfig()
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    writers = [_ShardWriter(out, name, shard_size) for name, _ in SPLITS]
    t0 = time.time()
    totals = {"candidates": 0, "passed": 0, "kept_right": 0, "targets": 0, "targets_with_reach": 0}
    fail_counts: dict[str, int] = {}
    by_style = {"tried": dict.fromkeys(STYLES, 0), "passed": dict.fromkeys(STYLES, 0)}
    tgt_band = np.zeros(len(HEIGHT_BANDS), dtype=int)
    tgt_band_ok = np.zeros(len(HEIGHT_BANDS), dtype=int)
    counts = {name: {"right": 0, "left": 0, "bands": {b[2]: 0 for b in HEIGHT_BANDS}, "styles": dict.fromkeys(STYLES,
              0)} for name, _ in SPLITS}
    made = 0
    batch_i = 0
    stopped = "count reached"
    bar = tqdm(total=count, unit="body", disable=not progress, smoothing=0.1)
    batch_times = []
    while made < count:
        if time_limit_s is not None and time.time() - t0 > time_limit_s:
            stopped = "time limit"
            break
        if max_batches is not None and batch_i >= max_batches:
            stopped = "batch limit"
            break
        rng = np.random.default_rng([seed, batch_i])
        tb = time.time()
        rec, st = synthesise_batch(rng, cfg, target_offset=batch_i * cfg.targets_per_batch)
        batch_times.append(time.time() - tb)
        batch_i += 1
        n_right = st["kept_right"]
        # keep whole (right, left) pairs and stop at the count
        take = min(n_right, (count - made + 1) // 2)
        sel = np.concatenate([np.arange(take), n_right + np.arange(take)])
        rec = {k: v[sel] for k, v in rec.items()}
        for k in totals:
            totals[k] += st[k]
        for k, v in st["fail_counts"].items():
            fail_counts[k] = fail_counts.get(k, 0) + v
        for s in STYLES:
            by_style["tried"][s] += st["tried_by_style"][s]
            by_style["passed"][s] += st["passed_by_style"][s]
        tgt_band += np.array(st["targets_by_band"])
        tgt_band_ok += np.array(st["targets_reached_by_band"])
        split = split_of(seed, rec["target_id"])
        bands = height_band(rec["height"])
        for si, (name, _) in enumerate(SPLITS):
            m = split == si
            if not m.any():
                continue
            part = {k: v[m] for k, v in rec.items()}
            writers[si].add(part)
            c = counts[name]
            c["right"] += int((part["grasp_type"] == 0).sum())
            c["left"] += int((part["grasp_type"] == 1).sum())
            for bi, b in enumerate(HEIGHT_BANDS):
                c["bands"][b[2]] += int((bands[m] == bi).sum())
            for i, s in enumerate(STYLES):
                c["styles"][s] += int((part["style"] == i).sum())
        made += len(sel)
        bar.update(len(sel))
        bar.set_postfix(accept=f"{totals['passed'] / max(1, totals['candidates']):.2f}",
                        s_per_batch=f"{np.mean(batch_times):.0f}")
    bar.close()
    for w in writers:
        w.close()
    elapsed = time.time() - t0
    manifest = {
        "what": "synthetic CReach reaching bodies (stand-in SMPL-X), canonical frame: y-up, floor y=0, facing +z, "
                "reaching wrist at x=z=0",
        "command": command,
        "seed": seed,
        "count_requested": count,
        "count": made,
        "stopped": stopped,
        "config": asdict(cfg),
        "body_model": "standin-smplx (female, male)",
        "body_files_sha256": {name: sha256_file(body_assets.STANDIN_DIR / name)
                              for name in ("smplx/SMPLX_FEMALE.npz", "smplx/SMPLX_MALE.npz", "annotations.json")},
        "fields": {k: list(v) for k, v in RECORD_FIELDS.items()},
        "condition_order": ["height", "direction_x", "direction_y", "direction_z", *[f"beta{i}" for i in range(10)],
                            "grasp_type"],
        "styles": list(STYLES),
        "arm_styles": list(ARM_STYLES),
        "genders": list(GENDERS),
        "height_bands": [{"name": b[2], "from_m": b[0], "to_m": min(b[1], HEIGHT_RANGE[1])} for b in HEIGHT_BANDS],
        "splits": {name: {**counts[name], "count": counts[name]["right"] + counts[name]["left"],
                          "shards": writers[i].files} for i, (name, _) in enumerate(SPLITS)},
        "acceptance": {
            **totals,
            "candidate_acceptance": totals["passed"] / max(1, totals["candidates"]),
            "target_acceptance": totals["targets_with_reach"] / max(1, totals["targets"]),
            "fail_counts": fail_counts,
            "by_style": by_style,
            "targets_by_band": dict(zip([b[2] for b in HEIGHT_BANDS], tgt_band.tolist(), strict=True)),
            "targets_reached_by_band": dict(zip([b[2] for b in HEIGHT_BANDS], tgt_band_ok.tolist(), strict=True)),
        },
        "timing": {
            "elapsed_s": elapsed, "batches": batch_i,
            "mean_batch_s": float(np.mean(batch_times)) if batch_times else None,
            "bodies_per_s": made / max(elapsed, 1e-9),
            "candidates_per_s": totals["candidates"] / max(elapsed, 1e-9),
            "threads": cfg.threads,
        },
        "tolerances": {"wrist_m": cfg.wrist_tol_m, "direction_deg": cfg.direction_tol_deg,
                       "gaze_deg": cfg.gaze_tol_deg, "limit_rad": cfg.limit_tol_rad,
                       "floor_contact_m": cfg.floor_contact_m, "com_margin_m": cfg.com_margin_m},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def load_split(root: Path, split: str) -> dict[str, np.ndarray]:
    """All records of one split of a dataset written by :func:`generate`."""
    root = Path(root)
    manifest = json.loads((root / "manifest.json").read_text())
    parts = [np.load(root / s["file"]) for s in manifest["splits"][split]["shards"]]
    if not parts:
        return {k: np.zeros((0, *shape)) for k, shape in RECORD_FIELDS.items()}
    return {k: np.concatenate([p[k] for p in parts]) for k in RECORD_FIELDS}


# ---------------------------------------------------------------------------------------------------------------
# preview sheet
# ---------------------------------------------------------------------------------------------------------------

def render_preview(rec: dict[str, np.ndarray], path: Path, per_band: int = 6, seed: int = 0,
                   views: tuple[str, ...] = ("right", "front_right"), size: int = 220) -> Path:
    """A PNG sheet: one row per height band, ``per_band`` random records each, from ``views``, all at one scale
    (a 1.6 m floor square and a 2.1 m mast fix the framing). The target is a red cube, the arm direction a red
    stick from it."""
    from service.core.render import PALETTE, MeshItem, encode_png, render_views

    rng = np.random.default_rng(seed)
    bands = height_band(rec["height"])
    floor_v = np.array([[-0.6, -0.002, -0.9], [0.6, -0.002, -0.9], [0.6, -0.002, 0.3], [-0.6, -0.002, 0.3]])
    floor = MeshItem(floor_v, np.array([[0, 2, 1], [0, 3, 2]]), PALETTE["floor"])
    mast = MeshItem(np.array([[0, 2.1, -0.3], [0.001, 2.1, -0.3], [0, 2.101, -0.3]]), np.array([[0, 1, 2]]),
                    (1.0, 1.0, 1.0))
    cube_v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    cube_f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                       [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    rows = []
    for bi in range(len(HEIGHT_BANDS)):
        ids = np.nonzero(bands == bi)[0]
        pick = rng.choice(ids, size=min(per_band, len(ids)), replace=False) if len(ids) else []
        tiles = []
        for i in pick:
            g = GENDERS[int(rec["gender"][i])]
            verts, _ = pose_smplx(g, rec["fullpose"][i:i + 1], rec["transl"][i:i + 1], rec["betas"][i:i + 1])
            w = rec["wrist"][i].astype(float)
            d = rec["direction"][i].astype(float)
            stick = w + np.outer(np.linspace(0, 0.35, 8), d)
            items = [floor, mast, MeshItem(verts[0], body_kit(g).faces, PALETTE["body"]),
                     MeshItem(cube_v * 0.025 + w, cube_f, PALETTE["marker"])]
            items += [MeshItem(cube_v * 0.008 + p, cube_f, PALETTE["marker"]) for p in stick[1:]]
            tiles.append(render_views(items, views=views, size=size))
        blank = np.full((size, size * len(views), 3), 255, np.uint8)
        tiles += [blank] * (per_band - len(tiles))
        row = np.concatenate(tiles, axis=1)
        row[:, :: size * len(views)] = 120  # tile separators
        rows.append(row)
        rows.append(np.full((3, row.shape[1], 3), 60, np.uint8))
    img = np.concatenate(rows[:-1], axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_png(img))
    return path
