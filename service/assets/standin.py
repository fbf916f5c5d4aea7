"""``grasp-service build-assets``: the free stand-in SMPL-X body and MANO hands, built from Anny.

Output (under ``out_dir``, by default ``models/bodies/standin``):
    smplx/SMPLX_{NEUTRAL,FEMALE,MALE}.npz   official SMPL-X v1.0-style files (10 shape + 10 expression directions)
    mano/MANO_{RIGHT,LEFT}.pkl              official MANO-style files, plain numpy (no chumpy)
    annotations.json                        hand correspondence, palm direction, gaze, feet, simplified body, ...
    model_card.json                         provenance, licences, command, seed, sha256 of every file, figures

Recipe, per gender set (NEUTRAL uses both genders):
 1. sample adults from Anny's calibrated phenotype distribution (fixed seed), pose each into the SMPL-X T-pose with
    Anny's own skinning, read the SMPL-X joints off Anny's bone heads (see ``anny_source``);
 2. make every sample exactly left/right symmetric (average with its mirror image; Anny's face differs from its
    mirror by at most 0.4 mm), so the left hand is exactly the mirror of the right;
 3. PCA of the vertices: v_template = the mean, shapedirs = the first 10 components scaled by their standard
    deviation, so β ~ N(0, I) spans the sampled adult population; β₁'s sign is chosen so +β₁ is taller;
 4. J_regressor: per joint, non-negative weights summing to one over nearby vertices, fitted by least squares to
    the Anny joints of all samples, so the regressed joints follow the shape;
 5. skinning weights from Anny's bones summed per SMPL-X joint (``anny_source.joint_groups``).
The hands are cut from the NEUTRAL body (and the gendered files use the same vertex ids). Pose correctives and
expression directions are zero.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import nnls
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from service.assets.formats import write_npz, write_pkl
from service.core.bodies.joints import (
    EXTRA_JOINT_KEYS,
    MANO_PARENTS,
    NUM_SMPLX_JOINTS,
    RIGHT_HAND_JOINTS,
    RIGHT_WRIST,
    SMPLX_JOINTS,
    SMPLX_PARENTS,
    smplx_mirror_permutation,
)
from service.core.checksums import sha256_file
from service.core.paths import STANDIN_DIR

GENDERS = ("neutral", "female", "male")
NUM_BETAS = 10
NUM_EXPRESSION = 10
# Where the mean body's pelvis joint is put (SMPL-X frame). The licensed SMPL-X templates have their pelvis near
# here (about 0.35 m below the origin), so translations transfer roughly between the two.
PELVIS_REST = np.array([0.0, -0.35, 0.0])
HAND_CUT_M = 0.012  # the hand is cut off the forearm this far above the wrist joint
MIRROR = np.array([-1.0, 1.0, 1.0])
MANO_JOINT_SLOTS = (RIGHT_WRIST, *RIGHT_HAND_JOINTS)  # SMPL-X joints of the right MANO hand, in MANO order


@dataclass
class BuildConfig:
    out_dir: Path
    seed: int = 20250301
    samples: int = 300
    previews: bool = True


@dataclass
class BodySet:
    gender: str
    v_template: np.ndarray  # [V,3]
    shapedirs: np.ndarray  # [V,3,10]
    std: np.ndarray  # [10] metres-norm of each component before scaling (for the card)
    explained: np.ndarray  # [10] fraction of variance
    j_regressor: np.ndarray  # [55,V]
    joint_rms_m: float
    heights: dict


# --------------------------------------------------------------------------------------------------------------
# mesh helpers

def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, 1), axis=0)


def _components(n: int, faces: np.ndarray) -> np.ndarray:
    e = _edges(faces)
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def _fps(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Farthest-point sampling (deterministic): indices into ``points``."""
    chosen = [start]
    d = np.linalg.norm(points - points[start], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.array(chosen)


def mirror_map(v: np.ndarray, tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """For each vertex the vertex at its mirror image (x -> -x), and a mask of vertices whose map is mutual."""
    dist, idx = cKDTree(v).query(v * MIRROR)
    ok = (dist < tol) & (idx[idx] == np.arange(len(v)))
    idx = np.where(ok, idx, np.arange(len(v)))
    return idx, ok


def symmetrise_vertices(v: np.ndarray, mirror: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Average [..., V, 3] with its mirror image where the mirror map holds."""
    out = v.copy()
    out[..., ok, :] = 0.5 * (v[..., ok, :] + v[..., mirror[ok], :] * MIRROR)
    return out


def symmetrise_joints(j: np.ndarray) -> np.ndarray:
    return 0.5 * (j + j[..., smplx_mirror_permutation(), :] * MIRROR)


# --------------------------------------------------------------------------------------------------------------
# fitting

def fit_joint_regressor(verts: np.ndarray, joints: np.ndarray, candidates: list[np.ndarray], mirror: np.ndarray,
                        mean_v: np.ndarray, dirs: np.ndarray, weight_sum: float = 10.0) -> tuple[np.ndarray, float]:
    """J_regressor [55,V] over ``candidates[j]`` with rows summing to one.

    Two steps per joint: non-negative least squares against the joints of all samples (a convex, local start),
    then the smallest correction that makes the regressor exact on the shape space: it regresses the mean joint
    from the mean shape and, for every beta direction, the joints' best linear motion along it (fitted over the
    samples). So J(β) = J_regressor·(v_template + shapedirs·β) follows Anny's rig as well as any linear model can.
    Left rows are the mirror of the right rows and midline rows are made symmetric. Returns the regressor and the
    RMS joint error over the samples (metres)."""
    n_samples, n_vert = verts.shape[:2]
    x = verts.reshape(n_samples, -1) - mean_v.reshape(-1)
    d = dirs.transpose(2, 0, 1).reshape(dirs.shape[2], -1)  # [10, 3V], scaled directions
    coeffs = x @ d.T / np.sum(d * d, axis=1)  # beta of each sample
    design = np.hstack([np.ones((n_samples, 1)), coeffs])
    lin = np.linalg.lstsq(design, joints.reshape(n_samples, -1), rcond=None)[0]  # [11, 55*3]
    j_mean = lin[0].reshape(NUM_SMPLX_JOINTS, 3)
    j_dirs = lin[1:].reshape(-1, NUM_SMPLX_JOINTS, 3)  # [10, 55, 3]
    reg = np.zeros((NUM_SMPLX_JOINTS, n_vert))
    perm = smplx_mirror_permutation()
    for j, name in enumerate(SMPLX_JOINTS):
        if name.startswith("left_"):
            continue
        c = candidates[j]
        a = verts[:, c, :].transpose(0, 2, 1).reshape(3 * n_samples, len(c))  # rows: sample x coordinate
        b = joints[:, j, :].reshape(3 * n_samples)
        w, _ = nnls(np.vstack([a, np.full((1, len(c)), weight_sum)]), np.concatenate([b, [weight_sum]]),
                    maxiter=50 * len(c))
        # exact constraints: sum 1, mean joint, joint motion along each direction (per coordinate)
        rows = [np.ones(len(c))] + [mean_v[c, k] for k in range(3)]
        rhs = [1.0] + [j_mean[j, k] for k in range(3)]
        for q in range(dirs.shape[2]):
            rows += [dirs[c, k, q] for k in range(3)]
            rhs += [j_dirs[q, j, k] for k in range(3)]
        cons, rhs = np.array(rows), np.array(rhs)
        w = w + np.linalg.lstsq(cons, rhs - cons @ w, rcond=None)[0]
        row = np.zeros(n_vert)
        row[c] = w
        mrow = np.zeros(n_vert)
        np.add.at(mrow, mirror, row)
        if perm[j] == j:  # midline: symmetric row
            reg[j] = 0.5 * (row + mrow)
        else:
            reg[j] = row
            reg[perm[j]] = mrow
    pred = (reg @ verts.transpose(1, 0, 2).reshape(n_vert, -1)).reshape(NUM_SMPLX_JOINTS, n_samples, 3)
    pred = pred.transpose(1, 0, 2)
    rms = float(np.sqrt(np.mean(np.sum((pred - joints) ** 2, -1))))
    return reg, rms


def joint_candidates(v: np.ndarray, joints: np.ndarray, comp: np.ndarray, eye_comp: dict[int, int],
                     hand_right: np.ndarray, hand_left: np.ndarray, mirror_ok: np.ndarray) -> list[np.ndarray]:
    """Vertices each joint may be regressed from: its nearest vertices of the right part of the mesh."""
    main = comp == np.bincount(comp).argmax()
    right_hand = np.zeros(len(v), bool)
    right_hand[hand_right] = True
    left_hand = np.zeros(len(v), bool)
    left_hand[hand_left] = True
    out = []
    for j, name in enumerate(SMPLX_JOINTS):
        if name in ("right_eye_smplhf", "left_eye_smplhf"):
            allowed = comp == eye_comp[j]
            k = 64
        elif j in MANO_JOINT_SLOTS:
            allowed = right_hand & mirror_ok
            k = 64 if j != RIGHT_WRIST else 128
        elif name.startswith("left_"):
            out.append(np.zeros(0, np.int64))  # left rows are the mirror of the right rows, not fitted
            continue
        else:
            allowed = main & mirror_ok & ~right_hand & ~left_hand
            k = 192
        ids = np.nonzero(allowed)[0]
        rel = v[ids] - joints[j]
        d = np.linalg.norm(rel, axis=1)
        # the nearest vertices in each octant around the joint, so the joint lies inside their convex hull
        octant = (rel[:, 0] > 0) * 4 + (rel[:, 1] > 0) * 2 + (rel[:, 2] > 0)
        picked = []
        for o in range(8):
            sel = np.nonzero(octant == o)[0]
            picked.extend(sel[np.argsort(d[sel], kind="stable")[:max(1, k // 8)]])
        out.append(np.sort(ids[np.array(picked, dtype=np.int64)]))
    return out


def shape_space(verts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """PCA: mean [V,3], directions [V,3,10] scaled to one standard deviation, std [10], explained fraction [10]."""
    n = len(verts)
    x = verts.reshape(n, -1)
    mean = x.mean(0)
    xc = x - mean
    # the SVD through the small sample Gram matrix (N x N): much faster than an SVD of the N x 3V matrix
    evals, evecs = np.linalg.eigh(xc @ xc.T)
    order = np.argsort(evals)[::-1]
    s = np.sqrt(np.clip(evals[order], 0.0, None))
    vt = (evecs[:, order[:NUM_BETAS]].T @ xc) / s[:NUM_BETAS, None]
    std = s[:NUM_BETAS] / np.sqrt(n - 1)
    dirs = vt[:NUM_BETAS] * std[:, None]
    # deterministic signs: +beta1 makes the body taller, the others have their largest entry positive
    for k in range(NUM_BETAS):
        d = dirs[k].reshape(-1, 3)
        if k == 0:
            top, bottom = np.argmax(mean.reshape(-1, 3)[:, 1]), np.argmin(mean.reshape(-1, 3)[:, 1])
            sign = np.sign(d[top, 1] - d[bottom, 1]) or 1.0
        else:
            sign = np.sign(dirs[k][np.argmax(np.abs(dirs[k]))]) or 1.0
        dirs[k] *= sign
    explained = s[:NUM_BETAS] ** 2 / np.sum(s ** 2)
    return mean.reshape(-1, 3), dirs.reshape(NUM_BETAS, -1, 3).transpose(1, 2, 0), std, explained


# --------------------------------------------------------------------------------------------------------------
# annotations

def hand_cut(v: np.ndarray, faces: np.ndarray, joints: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    """Right-hand vertex ids (sorted): the part of the arm beyond a plane across the forearm ``HAND_CUT_M`` above
    the wrist joint, keeping only vertices of faces wholly inside (a clean wrist opening, one boundary loop)."""
    wrist, elbow = joints[RIGHT_WRIST], joints[19]
    axis = (elbow - wrist) / np.linalg.norm(elbow - wrist)
    near_arm = np.linalg.norm(np.cross(v - wrist, axis), axis=1) < 0.2
    inside = allowed & near_arm & ((v - wrist) @ axis < HAND_CUT_M)
    kept = faces[inside[faces].all(1)]
    ids = np.unique(kept)
    # the largest connected piece only (no stray triangles)
    local = np.full(len(v), -1)
    local[ids] = np.arange(len(ids))
    comp = _components(len(ids), local[kept])
    return np.sort(ids[comp == np.bincount(comp).argmax()])


def _boundary_vertices(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, 1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    return np.unique(uniq[counts == 1])


def wrist_cap(faces: np.ndarray) -> np.ndarray:
    """Triangles that close the hand's single wrist opening, wound like the rest of the surface (a fan from one
    ring vertex, no new vertices), so hand + cap is watertight and its normals point outwards."""
    directed = {(int(a), int(b)) for f in faces for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    nxt = {}
    for a, b in directed:
        if (b, a) not in directed:
            nxt[a] = b
    if not nxt:
        return np.zeros((0, 3), np.int64)
    start = min(nxt)
    loop = [start]
    while nxt[loop[-1]] != start:
        loop.append(nxt[loop[-1]])
        if len(loop) > len(nxt):
            raise RuntimeError("the hand's boundary is not one loop")
    if len(loop) != len(nxt):
        raise RuntimeError("the hand has more than one opening")
    # boundary half-edges run l_i -> l_i+1 in the hand's faces; cap faces must contain l_i+1 -> l_i
    cap = [(loop[0], loop[i + 1], loop[i]) for i in range(1, len(loop) - 1)]
    return np.array(cap, dtype=np.int64)


def simplified_body(v: np.ndarray, faces: np.ndarray, allowed: np.ndarray, k: int = 600):
    """~k well-spread vertices and the adjacency of their geodesic Voronoi cells on the mesh."""
    ids = np.nonzero(allowed)[0]
    picks = ids[_fps(v[ids], k, start=int(np.argmax(v[ids, 1])))]
    e = _edges(faces)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    n = len(v)
    graph = coo_matrix((np.concatenate([length, length]), (np.concatenate([e[:, 0], e[:, 1]]),
                                                           np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)).tocsr()
    _, _, sources = dijkstra(graph, directed=True, indices=picks, return_predecessors=True, min_only=True)
    slot = np.full(n, -1)
    slot[picks] = np.arange(len(picks))
    cell = np.where(sources >= 0, slot[np.maximum(sources, 0)], -1)
    a, b = cell[e[:, 0]], cell[e[:, 1]]
    keep = (a >= 0) & (b >= 0) & (a != b)
    adj = np.unique(np.sort(np.stack([a[keep], b[keep]], 1), 1), axis=0)
    return picks, adj


def build_annotations(v: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray, comp: np.ndarray,
                      eye_comp: dict[int, int], hand_right: np.ndarray, hand_left: np.ndarray,
                      mano_faces: np.ndarray, anny_toe_weights: dict[str, np.ndarray]) -> dict:
    """annotations.json content, computed on the NEUTRAL template (SMPL-X frame, T-pose, palms down)."""
    vn = _vertex_normals(v, faces)
    main = comp == np.bincount(comp).argmax()
    hv = v[hand_right]
    hn = vn[hand_right]
    hw = weights[hand_right][:, list(MANO_JOINT_SLOTS)]
    # palm direction: from a back-of-hand vertex through the middle of the palm (palms face -y at rest)
    palm_centre = 0.5 * (joints[RIGHT_WRIST] + joints[SMPLX_JOINTS.index("right_middle1")])
    core = (hw[:, 0] > 0.9) & (np.abs(hv[:, 0] - palm_centre[0]) < 0.02) & (np.abs(hv[:, 2] - palm_centre[2]) < 0.015)
    back = np.nonzero(core & (hn[:, 1] > 0.8))[0]
    a = back[np.argmin(np.linalg.norm(hv[back][:, [0, 2]] - palm_centre[[0, 2]], axis=1))]
    front = np.nonzero(core & (hn[:, 1] < -0.8))[0]
    through = hv[front] - hv[a]
    b = front[np.argmax((through @ np.array([0.0, -1.0, 0.0])) / np.linalg.norm(through, axis=1))]
    d = hv[b] - hv[a]
    d /= np.linalg.norm(d)
    # interaction vertices: spread over the palm side (normals towards the palm direction)
    palm_side = np.nonzero(hn @ d > 0.3)[0]
    inter = np.sort(palm_side[_fps(hv[palm_side], 99, start=int(np.where(palm_side == b)[0][0]))])
    tips = {}
    for finger in ("thumb", "index", "middle", "ring", "pinky"):
        j3 = SMPLX_JOINTS.index(f"right_{finger}3")
        distal = np.nonzero(weights[hand_right, j3] > 0.5)[0]
        axis = joints[j3] - joints[j3 - 1]
        axis /= np.linalg.norm(axis)
        tips[finger] = int(distal[np.argmax((hv[distal] - joints[j3]) @ axis)])
    ring = _boundary_vertices(mano_faces)
    cap = wrist_cap(mano_faces)

    # head: gaze from the back of the head to between the eyes, at eye height on the midline
    eyes_y = 0.5 * (joints[23, 1] + joints[24, 1])
    mid = main & (np.abs(v[:, 0]) < 0.004) & (np.abs(v[:, 1] - eyes_y) < 0.006)
    mid_ids = np.nonzero(mid)[0]
    head_w = weights[:, SMPLX_JOINTS.index("head")] > 0.5
    mid_ids = mid_ids[head_w[mid_ids]]
    between_eyes = int(mid_ids[np.argmax(v[mid_ids, 2])])
    back_of_head = int(mid_ids[np.argmin(v[mid_ids, 2])])
    # extra joints (the vertex joints smplx appends)
    face_mid = np.nonzero(main & head_w & (np.abs(v[:, 0]) < 0.004) & (v[:, 1] < eyes_y) &
                          (v[:, 1] > eyes_y - 0.06))[0]
    nose = int(face_mid[np.argmax(v[face_mid, 2])])
    extra = {"nose": nose}
    for side, j in (("right", 24), ("left", 23)):
        eye = np.nonzero(comp == eye_comp[j])[0]
        extra[f"{side}_eye"] = int(eye[np.argmax(v[eye, 2])])
    for side, sgn in (("right", -1.0), ("left", 1.0)):
        ear_band = np.nonzero(main & head_w & (np.abs(v[:, 1] - (eyes_y - 0.015)) < 0.01))[0]
        extra[f"{side}_ear"] = int(ear_band[np.argmax(sgn * v[ear_band, 0])])
    for side, s in (("left", "L"), ("right", "R")):
        big = np.nonzero(anny_toe_weights[f"toe1-2.{s}"] > 0.5)[0]
        small = np.nonzero(anny_toe_weights[f"toe5-3.{s}"] > 0.5)[0]
        extra[f"{side}_big_toe"] = int(big[np.argmax(v[big, 2])])
        extra[f"{side}_small_toe"] = int(small[np.argmax(v[small, 2])])
        foot = weights[:, SMPLX_JOINTS.index(f"{side}_ankle")] + weights[:, SMPLX_JOINTS.index(f"{side}_foot")]
        sole = np.nonzero((foot > 0.5) & (v[:, 1] < v[:, 1].min() + 0.03))[0]
        extra[f"{side}_heel"] = int(sole[np.argmin(v[sole, 2])])
    for finger, i in tips.items():
        extra[f"right_{finger}_tip"] = int(hand_right[i])
        extra[f"left_{finger}_tip"] = int(hand_left[i])
    extra = {k: extra[k] for k, _ in EXTRA_JOINT_KEYS}
    feet = []
    for side in ("left", "right"):
        foot = weights[:, SMPLX_JOINTS.index(f"{side}_ankle")] + weights[:, SMPLX_JOINTS.index(f"{side}_foot")]
        feet.extend(np.nonzero((foot > 0.5) & main & (v[:, 1] < joints[SMPLX_JOINTS.index(f"{side}_ankle"), 1]))[0])
    simp, adj = simplified_body(v, faces, main, 600)
    return {
        "mano": {
            "palm_direction_vertices": [int(a), int(b)],
            "interaction_vertices": [int(i) for i in inter],
            "wrist_ring": [int(i) for i in ring],
            "wrist_cap_faces": cap.tolist(),
            "fingertips": {k: int(i) for k, i in tips.items()},
            "num_vertices": len(hand_right),
        },
        "smplx": {
            "right_hand_vertices": [int(i) for i in hand_right],
            "left_hand_vertices": [int(i) for i in hand_left],
            "gaze_vertices": [back_of_head, between_eyes],
            "feet_vertices": [int(i) for i in sorted(feet)],
            "simplified_vertices": [int(i) for i in simp],
            "simplified_adjacency": adj.tolist(),
            "extra_joint_vertices": extra,
            "num_vertices": len(v),
        },
        "notes": {
            "palm_direction": "d = unit(v[b] - v[a]): a on the back of the hand, b in the middle of the palm; "
                              "d points out of the palm towards a grasped object ((0, -1, 0) at rest)",
            "left_hand": "left_hand_vertices[i] matches vertex i of MANO_LEFT, the x-mirror of MANO_RIGHT vertex i; "
                         "the mano ids are the same for both hands",
            "gaze": "unit(v[between_eyes] - v[back_of_head]) points forward (+z) at rest",
            "wrist_cap_faces": "triangles closing the wrist opening of MANO_RIGHT (watertight with its faces); "
                               "for MANO_LEFT swap the last two columns, as for its faces",
            "simplified": "farthest-point samples of the body surface; adjacency = neighbouring geodesic cells",
        },
    }


def face_landmarks(v: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray, main: np.ndarray):
    """Placeholder landmark arrays the smplx loader requires: 51 well-spread front-of-face triangles (barycentric
    centre), and a 79 x 17 contour table that repeats one set of 17 jaw-line triangles. They are not the 68-point
    landmark convention of the licensed model."""
    c = v[faces].mean(1)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    head = joints[SMPLX_JOINTS.index("head")]
    in_head = main[faces].all(1) & (weights[faces, SMPLX_JOINTS.index("head")].min(1) > 0.5)
    front = np.nonzero(in_head & (fn[:, 2] > 0.6) & (c[:, 2] > head[2] + 0.05) & (c[:, 1] > head[1] - 0.03))[0]
    lmk = np.sort(front[_fps(c[front], 51)])
    side = np.nonzero(in_head & (np.abs(fn[:, 0]) > 0.5) & (c[:, 1] < head[1] + 0.02) & (c[:, 2] > head[2]))[0]
    contour = np.sort(side[_fps(c[side], 17)])
    return {
        "lmk_faces_idx": lmk.astype(np.int64),
        "lmk_bary_coords": np.full((51, 3), 1.0 / 3.0, np.float32),
        "dynamic_lmk_faces_idx": np.tile(contour.astype(np.int64), (79, 1)),
        "dynamic_lmk_bary_coords": np.full((79, 17, 3), 1.0 / 3.0, np.float32),
    }


# --------------------------------------------------------------------------------------------------------------
# the build

def _kintree(parents) -> np.ndarray:
    p = np.array(parents, dtype=np.int64)
    p[0] = -1
    return np.stack([p, np.arange(len(p), dtype=np.int64)])


def _stature(v: np.ndarray) -> float:
    return float(v[:, 1].max() - v[:, 1].min())


def build(cfg: BuildConfig, log=print) -> dict:
    """Build every stand-in file under ``cfg.out_dir``; returns the model card (also written)."""
    from service.assets import anny_source as A

    t0 = time.time()
    model = A.load_anny()
    log(f"anny {A.anny_version()} loaded in {time.time() - t0:.0f} s")
    faces = A.faces(model)
    n_vert = int(model.template_vertices.shape[0])
    template_anny = model.template_vertices.detach().numpy()
    mirror, mirror_ok = mirror_map(template_anny * np.array([1.0, 1.0, 1.0]))
    comp = _components(n_vert, faces)
    main = comp == np.bincount(comp).argmax()
    weights_raw = A.smplx_weights(model)
    perm = smplx_mirror_permutation()
    weights = weights_raw.copy()
    weights[mirror_ok] = 0.5 * (weights_raw[mirror_ok] + weights_raw[mirror[mirror_ok]][:, perm])
    labels = list(model.bone_labels)
    bw = model.vertex_bone_weights.detach().numpy()
    bi = model.vertex_bone_indices.detach().numpy()
    toe_weights = {}
    for name in ("toe1-2.L", "toe5-3.L", "toe1-2.R", "toe5-3.R"):
        toe_weights[name] = (bw * (bi == labels.index(name))).sum(1)

    # hands: the right hand is cut by a plane across the forearm just above the wrist joint; the left is its mirror
    rest = A.posed_batch(model, A.mean_phenotype(model, "neutral"))
    hand_right = hand_cut(rest["vertices"][0], faces, rest["joints"][0], main & mirror_ok)
    hand_left = mirror[hand_right]
    # hand vertices move with the hand only: forearm weight folds into the wrist (exact MANO <-> SMPL-X match)
    for ids, wrist, elbow in ((hand_right, RIGHT_WRIST, 19), (hand_left, 20, 18)):
        weights[ids, wrist] += weights[ids, elbow]
        weights[ids, elbow] = 0.0
    weights /= weights.sum(1, keepdims=True)
    eye_comp = {}
    for j in (23, 24):
        w_eye = weights[:, j]
        eye_comp[j] = int(np.bincount(comp[w_eye > 0.5]).argmax())

    sets: dict[str, BodySet] = {}
    hw = None
    for gi, gender in enumerate(GENDERS):
        t = time.time()
        ph = A.sample_adult_phenotypes(model, gender, cfg.samples, cfg.seed + gi)
        posed = A.posed_batch(model, ph)
        verts = symmetrise_vertices(posed["vertices"], mirror, mirror_ok)
        joints = symmetrise_joints(posed["joints"])
        mean_v, dirs, std, explained = shape_space(verts)
        mean_j = joints.mean(0)
        cands = joint_candidates(mean_v, mean_j, comp, eye_comp, hand_right, hand_left, mirror_ok)
        reg, rms = fit_joint_regressor(verts, joints, cands, mirror, mean_v, dirs)
        shift = PELVIS_REST - reg[0] @ mean_v
        v_template = mean_v + shift
        heights = {"beta0": _stature(v_template), "beta1_plus2": _stature(v_template + 2 * dirs[:, :, 0]),
                   "beta1_minus2": _stature(v_template - 2 * dirs[:, :, 0]),
                   "samples_p5_p95": [float(np.percentile([_stature(x) for x in verts], q)) for q in (5, 95)]}
        sets[gender] = BodySet(gender, v_template, dirs, std, explained, reg, rms, heights)
        log(f"{gender}: {cfg.samples} adults posed and fitted in {time.time() - t:.0f} s; joint RMS "
            f"{rms * 1000:.2f} mm; stature {heights['beta0']:.3f} m (beta1 = -2/+2: "
            f"{heights['beta1_minus2']:.3f}/{heights['beta1_plus2']:.3f})")
        if gender == "neutral":
            hw = (v_template, reg @ v_template)

    out = Path(cfg.out_dir)
    written: list[Path] = []
    v_neutral, j_neutral = hw
    landmarks = face_landmarks(v_neutral, faces, weights, j_neutral, main)
    zeros45 = np.zeros(45, np.float32)
    for gender, s in sets.items():
        shapedirs = np.concatenate([s.shapedirs, np.zeros((n_vert, 3, NUM_EXPRESSION))], axis=2)
        arrays = {
            "v_template": s.v_template.astype(np.float32),
            "f": faces.astype(np.int64),
            "shapedirs": shapedirs.astype(np.float32),
            "posedirs": np.zeros((n_vert, 3, (NUM_SMPLX_JOINTS - 1) * 9), np.float32),
            "J_regressor": s.j_regressor.astype(np.float32),
            "weights": weights.astype(np.float32),
            "kintree_table": _kintree(SMPLX_PARENTS),
            "hands_componentsl": np.eye(45, dtype=np.float32),
            "hands_componentsr": np.eye(45, dtype=np.float32),
            "hands_meanl": zeros45,
            "hands_meanr": zeros45,
            **landmarks,
        }
        path = out / "smplx" / f"SMPLX_{gender.upper()}.npz"
        write_npz(path, arrays)
        written.append(path)

    # MANO from the NEUTRAL body: the hand's vertices, its faces, its joints' weights and regressor rows
    s = sets["neutral"]
    inside = np.zeros(n_vert, bool)
    inside[hand_right] = True
    local = np.full(n_vert, -1)
    local[hand_right] = np.arange(len(hand_right))
    mano_faces = local[faces[inside[faces].all(1)]]
    j_rest = s.j_regressor @ s.v_template
    wrist_rest = j_rest[RIGHT_WRIST]
    slots = list(MANO_JOINT_SLOTS)
    mano_w = weights[hand_right][:, slots]
    if not np.allclose(mano_w.sum(1), 1.0, atol=1e-6):
        raise RuntimeError("hand vertices carry weight outside the hand")
    mano_reg = s.j_regressor[slots][:, hand_right]
    if not np.allclose(mano_reg.sum(1), 1.0, atol=1e-6):
        raise RuntimeError("hand joints regressed from vertices outside the hand")
    hands = {}
    for side in ("right", "left"):
        m = MIRROR if side == "left" else np.ones(3)
        f = mano_faces if side == "right" else mano_faces[:, [0, 2, 1]]
        hands[side] = {
            "v_template": ((s.v_template[hand_right] - wrist_rest) * m).astype(np.float32),
            "f": f.astype(np.int64),
            "shapedirs": (s.shapedirs[hand_right] * m[None, :, None]).astype(np.float32),
            "posedirs": np.zeros((len(hand_right), 3, 15 * 9), np.float32),
            "J_regressor": mano_reg.astype(np.float32),
            "weights": mano_w.astype(np.float32),
            "kintree_table": _kintree(MANO_PARENTS),
            "hands_components": np.eye(45, dtype=np.float32),
            "hands_mean": zeros45,
            "bs_style": "lbs",
            "bs_type": "lrotmin",
        }
        path = out / "mano" / f"MANO_{side.upper()}.pkl"
        write_pkl(path, hands[side])
        written.append(path)

    ann = build_annotations(s.v_template, faces, weights, j_rest, comp, eye_comp, hand_right, hand_left,
                            mano_faces, toe_weights)
    ann["mano"]["wrist_offset"] = [float(x) for x in wrist_rest.astype(np.float32)]
    ann["notes"]["wrist_offset"] = ("MANO_RIGHT vertex i = SMPLX_NEUTRAL vertex right_hand_vertices[i] - wrist_offset "
                                    "at beta = 0 (the right wrist joint is the MANO origin)")
    ann_path = out / "annotations.json"
    ann_path.write_text(json.dumps(ann, indent=1, sort_keys=True) + "\n")
    written.append(ann_path)

    card = {
        "name": "standin-anny",
        "what": "Free stand-in SMPL-X body (neutral/female/male) and MANO hands in the official file formats, "
                "built from the Anny parametric body model.",
        "provenance": "standin",
        "licence": {
            "these files": "Apache-2.0 (derived from Anny; see below)",
            "anny code": "Apache-2.0 (NAVER Corp.)",
            "anny / MakeHuman assets": "CC0-1.0",
        },
        "source": {"package": "anny", "version": A.anny_version(),
                   "topology": "default (as quads, split by service.assets.anny_source.split_quads)", "rig": "default"},
        "command": "grasp-service build-assets" + ("" if out == default_out_dir() else f" --out {out}")
                   + ("" if cfg.seed == BuildConfig.seed else f" --seed {cfg.seed}")
                   + ("" if cfg.samples == BuildConfig.samples else f" --samples {cfg.samples}"),
        "seed": cfg.seed,
        "samples_per_gender": cfg.samples,
        "counts": {"smplx_vertices": n_vert, "smplx_faces": len(faces), "smplx_joints": NUM_SMPLX_JOINTS,
                   "mano_vertices": len(hand_right), "mano_faces": len(mano_faces), "mano_joints": 16,
                   "betas": NUM_BETAS, "expression": NUM_EXPRESSION},
        "decisions": {
            "pose_correctives": "zero (posedirs are all zeros)",
            "expression": "10 zero directions (the SMPL-X v1.0 layout: 10 shape + 10 expression)",
            "betas": "PCA of adult Anny phenotypes (age 18-80); each direction scaled by its standard deviation",
            "hand_pca": "identity components, zero mean (use use_pca=False, flat_hand_mean=True)",
            "landmarks": "placeholder face triangles; not the licensed model's landmark convention",
            "jaw": "no Anny bone: placed in the head, no skinning weight",
        },
        "figures": {
            g: {"joint_regressor_rms_mm": round(b.joint_rms_m * 1000, 3),
                "stature_m": {k: (round(x, 4) if isinstance(x, float) else [round(y, 4) for y in x])
                              for k, x in b.heights.items()},
                "pca_explained_variance": [round(float(x), 5) for x in b.explained],
                "pca_std": [round(float(x), 5) for x in b.std]}
            for g, b in sets.items()
        },
        "files": {str(p.relative_to(out)): sha256_file(p) for p in written},
    }
    if cfg.previews:
        from service.assets.previews import render_previews

        card["previews"] = [str(p.relative_to(out)) for p in render_previews(out / "previews", standin_dir=out)]
    (out / "model_card.json").write_text(json.dumps(card, indent=1) + "\n")
    log(f"wrote {len(written)} files and model_card.json to {out} in {time.time() - t0:.0f} s")
    return card


def default_out_dir() -> Path:
    return STANDIN_DIR
