"""The stand-in SMPL-X body of each gender as the solver uses it: its arrays, the vertex subsets it skins and the
interior points that carry its mass."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

from service.core.bodies import assets as body_assets
from service.core.bodies.joints import NUM_SMPLX_JOINTS, SMPLX_PARENTS
from service.training.synth.reaches.config import NUM_BODY


def _anchor(j: int) -> int:
    """The body joint (< 22) whose frame carries joint j (jaw and eyes: head; fingers: their wrist)."""
    while j >= NUM_BODY:
        j = SMPLX_PARENTS[j]
    return j


ANCHORS = np.array([_anchor(j) for j in range(NUM_SMPLX_JOINTS)])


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
        for j in range(25, NUM_SMPLX_JOINTS):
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

    def rest_joints(self, betas: np.ndarray) -> np.ndarray:
        """The 55 joints of the shaped rest bodies [B,55,3]."""
        return self.J_template[None] + np.einsum("jcb,nb->njc", self.J_shapedirs, betas)


@functools.cache
def body_kit(gender: str) -> BodyKit:
    """The kit of a gender, built once per process; every gender shares the female kit's vertex subsets."""
    if gender == "female":
        return BodyKit("female")
    return BodyKit(gender, like=body_kit("female"))
