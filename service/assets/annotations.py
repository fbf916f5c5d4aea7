"""The stand-in's annotations (``annotations.json``): the hands cut from the body and their wrist cap, the
hand correspondence, palm direction, interaction, gaze and feet vertices, the simplified body for penetration,
and placeholder face landmarks."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from service.assets.topology import boundary_vertices, components, edges, farthest_points, vertex_normals
from service.core.bodies.joints import (
    EXTRA_JOINT_KEYS,
    RIGHT_HAND_JOINTS,
    RIGHT_WRIST,
    SMPLX_JOINTS,
)

HAND_CUT_M = 0.012  # the hand is cut off the forearm this far above the wrist joint
MANO_JOINT_SLOTS = (RIGHT_WRIST, *RIGHT_HAND_JOINTS)  # SMPL-X joints of the right MANO hand, in MANO order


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
    comp = components(len(ids), local[kept])
    return np.sort(ids[comp == np.bincount(comp).argmax()])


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


def simplified_body(v: np.ndarray, faces: np.ndarray, allowed: np.ndarray, k: int = 600
                    ) -> tuple[np.ndarray, np.ndarray]:
    """~k well-spread vertices and the adjacency of their geodesic Voronoi cells on the mesh."""
    ids = np.nonzero(allowed)[0]
    picks = ids[farthest_points(v[ids], k, start=int(np.argmax(v[ids, 1])))]
    e = edges(faces)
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
    vn = vertex_normals(v, faces)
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
    inter = np.sort(palm_side[farthest_points(hv[palm_side], 99, start=int(np.where(palm_side == b)[0][0]))])
    tips = {}
    for finger in ("thumb", "index", "middle", "ring", "pinky"):
        j3 = SMPLX_JOINTS.index(f"right_{finger}3")
        distal = np.nonzero(weights[hand_right, j3] > 0.5)[0]
        axis = joints[j3] - joints[j3 - 1]
        axis /= np.linalg.norm(axis)
        tips[finger] = int(distal[np.argmax((hv[distal] - joints[j3]) @ axis)])
    ring = boundary_vertices(mano_faces)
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


def face_landmarks(v: np.ndarray, faces: np.ndarray, weights: np.ndarray, joints: np.ndarray, main: np.ndarray
                   ) -> dict[str, np.ndarray]:
    """Placeholder landmark arrays the smplx loader requires: 51 well-spread front-of-face triangles (barycentric
    centre), and a 79 x 17 contour table that repeats one set of 17 jaw-line triangles. They are not the 68-point
    landmark convention of the licensed model."""
    c = v[faces].mean(1)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    head = joints[SMPLX_JOINTS.index("head")]
    in_head = main[faces].all(1) & (weights[faces, SMPLX_JOINTS.index("head")].min(1) > 0.5)
    front = np.nonzero(in_head & (fn[:, 2] > 0.6) & (c[:, 2] > head[2] + 0.05) & (c[:, 1] > head[1] - 0.03))[0]
    lmk = np.sort(front[farthest_points(c[front], 51)])
    side = np.nonzero(in_head & (np.abs(fn[:, 0]) > 0.5) & (c[:, 1] < head[1] + 0.02) & (c[:, 2] > head[2]))[0]
    contour = np.sort(side[farthest_points(c[side], 17)])
    return {
        "lmk_faces_idx": lmk.astype(np.int64),
        "lmk_bary_coords": np.full((51, 3), 1.0 / 3.0, np.float32),
        "dynamic_lmk_faces_idx": np.tile(contour.astype(np.int64), (79, 1)),
        "dynamic_lmk_bary_coords": np.full((79, 17, 3), 1.0 / 3.0, np.float32),
    }
