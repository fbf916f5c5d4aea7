"""The stand-in SMPL-X body and MANO hands (models/bodies/standin) and the body-model layer (service/core/bodies)."""

from __future__ import annotations

import contextlib
import io
import warnings

import numpy as np
import pytest
import smplx
import torch

from service.core.bodies import assets as A
from service.core.bodies import hand_poses
from service.core.bodies.hands import body_to_hand, global_rotations, hand_on_body
from service.core.bodies.joints import (
    EXTRA_JOINT_KEYS,
    SMPLX_JOINTS,
    SMPLX_PARENTS,
    mirror_axis_angle,
    mirror_full_pose,
)
from service.core.bodies.models import ManoHand, SmplxBody

STANDIN = A.STANDIN_DIR
M = np.array([-1.0, 1.0, 1.0])


def _quiet_create(*args, **kwargs):
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        return smplx.create(*args, **kwargs)


@pytest.fixture(scope="module")
def ann():
    return A.load_annotations(A.find("standin-smplx-neutral"))


@pytest.fixture(scope="module")
def body():
    return SmplxBody(A.find("standin-smplx-neutral"))


@pytest.fixture(scope="module")
def hands():
    return {s: ManoHand(A.find(f"standin-mano-{s}")) for s in ("right", "left")}


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float64)


# ---------------------------------------------------------------------------------------------- loading


@pytest.mark.parametrize("gender", ["neutral", "female", "male"])
@pytest.mark.parametrize("batch", [1, 3])
def test_smplx_create_with_official_arguments(gender, batch):
    model = _quiet_create(str(STANDIN), model_type="smplx", gender=gender, num_betas=10, ext="npz",
                          use_pca=False, flat_hand_mean=True, batch_size=batch)
    assert model.num_betas == 10 and model.num_expression_coeffs == 10
    assert model.J_regressor.shape[0] == 55 and len(model.parents) == 55
    assert model.parents.tolist() == [-1, *SMPLX_PARENTS[1:]]
    out = model(betas=torch.randn(batch, 10), body_pose=0.2 * torch.randn(batch, 63),
                right_hand_pose=0.3 * torch.randn(batch, 45))
    assert out.vertices.shape == (batch, model.v_template.shape[0], 3)
    assert out.joints.shape[1] == 55 + 21 + 51
    assert torch.isfinite(out.vertices).all()


@pytest.mark.parametrize("side", ["right", "left"])
def test_mano_create_with_official_arguments(side):
    hand = _quiet_create(str(STANDIN), model_type="mano", is_rhand=side == "right", use_pca=False,
                         num_pca_comps=45, flat_hand_mean=True, batch_size=2)
    out = hand(hand_pose=0.3 * torch.randn(2, 45), global_orient=torch.randn(2, 3), transl=torch.randn(2, 3))
    assert out.joints.shape == (2, 16, 3)
    assert out.vertices.shape[0] == 2 and torch.isfinite(out.vertices).all()


def test_wrapper_any_batch_size(body, hands):
    for b in (1, 2, 7):
        out = body(betas=torch.randn(b, 10), global_orient=torch.randn(b, 3))
        assert out.vertices.shape[0] == b and out.joints.shape[:2] == (b, 127)
        assert hands["right"](hand_pose=torch.randn(b, 45)).vertices.shape[0] == b
    # broadcast of batch-1 parameters, and one-dimensional parameters
    out = body(betas=torch.zeros(10), body_pose=torch.zeros(4, 63))
    assert out.vertices.shape[0] == 4
    with pytest.raises(ValueError):
        body(betas=torch.zeros(2, 9))
    with pytest.raises(ValueError):
        body(bogus=torch.zeros(1, 3))


def test_all_zero_pose_blend_shapes_take_no_memory_and_pose_the_same(body, hands):
    """The stand-in bodies' pose blend shapes are all zero: kept as never-written pages, they give the same
    vertices as the zeros the file holds, bit for bit."""
    p = {"betas": 0.5 * torch.randn(3, 10), "body_pose": 0.3 * torch.randn(3, 63),
         "right_hand_pose": 0.3 * torch.randn(3, 45), "global_orient": torch.randn(3, 3)}
    for model, params in ((body, p), (hands["right"], {"hand_pose": 0.3 * torch.randn(3, 45)})):
        stored = model.model.posedirs
        assert not stored.any()
        out = model(**params).vertices
        model.model.posedirs = torch.zeros_like(stored)
        try:
            assert torch.equal(model(**params).vertices, out)
        finally:
            model.model.posedirs = stored
    sx = _quiet_create(str(STANDIN), model_type="smplx", gender="neutral", num_betas=10, ext="npz", use_pca=False,
                       flat_hand_mean=True, batch_size=3)
    assert torch.equal(sx(**p).vertices, body(**p).vertices)  # the smplx library with the file's own arrays


def test_extra_joints_use_annotated_vertices(body, ann):
    out = body(body_pose=0.3 * torch.randn(1, 63))
    ids = [ann["smplx"]["extra_joint_vertices"][k] for k, _ in EXTRA_JOINT_KEYS]
    assert torch.allclose(out.joints[0, 55:76], out.vertices[0, ids])
    # the smplx library's own ids (for the licensed mesh) are not the stand-in's
    assert ids[0] != 9120


def test_asset_ids_and_unknown_id():
    ids = [a.id for a in A.discover()]
    assert ids == ["standin-smplx-neutral", "standin-smplx-female", "standin-smplx-male",
                   "standin-mano-right", "standin-mano-left"]
    with pytest.raises(A.UnknownAsset):
        A.find("official-smplx-neutral")


# ---------------------------------------------------------------------------------------------- geometry


def _stature(v: np.ndarray) -> float:
    return float(v[:, 1].max() - v[:, 1].min())


def test_neutral_proportions(body):
    v = _np(body().vertices[0])
    h = _stature(v)
    assert 1.60 <= h <= 1.85
    span = v[:, 0].max() - v[:, 0].min()
    assert abs(span - h) / h <= 0.08
    # canonical frame: y-up, facing +z (the nose is in front of the head joint), left (+x) arm
    j = _np(body.rest_joints()[0])
    assert j[SMPLX_JOINTS.index("head"), 1] > j[0, 1] > j[SMPLX_JOINTS.index("left_ankle"), 1]
    assert j[SMPLX_JOINTS.index("left_wrist"), 0] > 0.5 > -0.5 > j[SMPLX_JOINTS.index("right_wrist"), 0]
    nose = v[A.load_annotations(body.asset)["smplx"]["extra_joint_vertices"]["nose"]]
    assert nose[2] > j[SMPLX_JOINTS.index("head"), 2] + 0.05
    # T-pose: arms along x at shoulder height, hands flat (finger joints within 1 cm of the wrist height; the thumb
    # hangs a little below the palm, as in the licensed model's flat hand)
    for side in ("left", "right"):
        sh, wr = j[SMPLX_JOINTS.index(f"{side}_shoulder")], j[SMPLX_JOINTS.index(f"{side}_wrist")]
        assert abs(sh[1] - wr[1]) < 0.03 and abs(sh[2] - wr[2]) < 0.03
    fingers = j[[*range(25, 37), *range(40, 52)]]
    assert np.all(np.abs(fingers[:, 1] - j[20, 1]) < 0.01)
    assert np.all(np.abs(j[[37, 38, 39, 52, 53, 54], 1] - j[20, 1]) < 0.05)
    # SMPL-X-like proportions: shoulder width, leg length relative to stature
    shoulders = j[SMPLX_JOINTS.index("left_shoulder"), 0] - j[SMPLX_JOINTS.index("right_shoulder"), 0]
    assert 0.18 * h < shoulders < 0.24 * h
    leg = j[SMPLX_JOINTS.index("left_hip"), 1] - j[SMPLX_JOINTS.index("left_ankle"), 1]
    assert 0.42 * h < leg < 0.52 * h


@pytest.mark.parametrize("asset_id", ["standin-smplx-neutral", "standin-smplx-female", "standin-smplx-male"])
def test_beta1_changes_stature(asset_id):
    body = SmplxBody(A.find(asset_id))
    b = torch.zeros(3, 10)
    b[1, 0], b[2, 0] = -2.0, 2.0
    v = _np(body(betas=b).vertices)
    h0, hm, hp = (_stature(x) for x in v)
    assert hp - h0 > 0.10 and h0 - hm > 0.10
    assert hm > 1.40 and hp < 2.05


def test_female_shorter_than_male():
    hf = _stature(_np(SmplxBody(A.find("standin-smplx-female"))().vertices[0]))
    hm = _stature(_np(SmplxBody(A.find("standin-smplx-male"))().vertices[0]))
    assert hm - hf > 0.08


def test_joints_follow_the_shape(body):
    b = torch.zeros(2, 10)
    b[1, 0] = 2.0
    j = _np(body.rest_joints(b))
    v = _np(body(betas=b).vertices)
    for k in range(2):  # the head joint stays inside the head, the ankles just above the floor
        assert v[k, :, 1].max() - j[k, SMPLX_JOINTS.index("head"), 1] < 0.25
        assert 0.03 < j[k, SMPLX_JOINTS.index("left_ankle"), 1] - v[k, :, 1].min() < 0.15


def test_symmetric_template(body, ann):
    v = _np(body().vertices[0])
    r, left = ann["smplx"]["right_hand_vertices"], ann["smplx"]["left_hand_vertices"]
    assert np.abs(v[left] - v[r] * M).max() < 1e-5
    j = _np(body.rest_joints()[0])
    assert abs(j[0, 0]) < 1e-5


# ---------------------------------------------------------------------------------------------- skinning


def _dominant(body: SmplxBody) -> np.ndarray:
    return _np(body.model.lbs_weights).argmax(1)


def test_elbow_bend_moves_forearm_only(body):
    pose = torch.zeros(1, 63)
    pose[0, 3 * (SMPLX_JOINTS.index("right_elbow") - 1) + 1] = 1.2  # bend about y
    rest = _np(body().vertices[0])
    bent = _np(body(body_pose=pose).vertices[0])
    moved = np.linalg.norm(bent - rest, axis=1)
    dom = _dominant(body)
    right_forearm_hand = np.isin(dom, [SMPLX_JOINTS.index("right_elbow"), SMPLX_JOINTS.index("right_wrist"),
                                       *range(40, 55)])
    left_arm = np.isin(dom, [SMPLX_JOINTS.index(n) for n in ("left_collar", "left_shoulder", "left_elbow",
                                                            "left_wrist")] + list(range(25, 40)))
    feet = np.isin(dom, [SMPLX_JOINTS.index(n) for n in ("left_ankle", "right_ankle", "left_foot", "right_foot")])
    assert moved[right_forearm_hand].min() > 0.002
    assert moved[right_forearm_hand].max() > 0.15
    assert moved[left_arm].max() < 1e-6 and moved[feet].max() < 1e-6


def test_index_flex_moves_only_the_index(body, ann):
    hp = torch.zeros(1, 45)
    hp[0, 2] = 1.0  # right_index1 about z: towards the palm
    rest = _np(body().vertices[0])
    flexed = _np(body(right_hand_pose=hp).vertices[0])
    moved = np.linalg.norm(flexed - rest, axis=1) > 1e-6
    w = _np(body.model.lbs_weights)
    index = [SMPLX_JOINTS.index(f"right_index{k}") for k in (1, 2, 3)]
    assert moved.sum() > 20
    assert np.all(w[moved][:, index].sum(1) > 0)  # everything that moved is skinned to the index finger
    tip = ann["smplx"]["extra_joint_vertices"]["right_index_tip"]
    assert np.linalg.norm(flexed[tip] - rest[tip]) > 0.03
    assert flexed[tip, 1] < rest[tip, 1] - 0.03  # towards the palm (-y at rest)
    middle_tip = ann["smplx"]["extra_joint_vertices"]["right_middle_tip"]
    assert np.allclose(flexed[middle_tip], rest[middle_tip])


# ---------------------------------------------------------------------------------------------- hands


def test_mano_hands_are_cut_from_the_body(body, hands, ann):
    v = _np(body().vertices[0])
    for side in ("right", "left"):
        hv = _np(hands[side]().vertices[0])
        corr = ann["smplx"][f"{side}_hand_vertices"]
        assert len(corr) == len(hv) == ann["mano"]["num_vertices"] and len(set(corr)) == len(corr)
        offset = np.array(ann["mano"]["wrist_offset"]) * (M if side == "left" else 1)
        assert np.abs(hv + offset - v[corr]).max() < 1e-4  # same vertices, the wrist moved to the origin


@pytest.mark.parametrize("side", ["right", "left"])
def test_hand_on_body_matches_under_random_poses(body, hands, ann, side):
    g = torch.Generator().manual_seed(3)
    b = 5
    params = {"betas": torch.randn(b, 10, generator=g), "global_orient": 0.6 * torch.randn(b, 3, generator=g),
              "body_pose": 0.3 * torch.randn(b, 63, generator=g), "transl": torch.randn(b, 3, generator=g),
              f"{side}_hand_pose": 0.5 * torch.randn(b, 45, generator=g)}
    hp = hand_on_body(body, hands[side], params, ann)
    hv = _np(hands[side](**hp).vertices)
    bv = _np(body(**params).vertices)[:, ann["smplx"][f"{side}_hand_vertices"]]
    assert np.linalg.norm(hv - bv, axis=-1).max() < 1e-3
    # at rest too
    hp0 = hand_on_body(body, hands[side], {}, ann)
    err0 = _np(hands[side](**hp0).vertices) - _np(body().vertices)[:, ann["smplx"][f"{side}_hand_vertices"]]
    assert np.abs(err0).max() < 1e-3
    # and back: a body whose hand lies on a given MANO hand
    start = {"betas": params["betas"], "body_pose": 0.2 * torch.randn(b, 63, generator=g)}
    moved = body_to_hand(body, hands[side], start, hp, ann)
    bv2 = _np(body(**moved).vertices)[:, ann["smplx"][f"{side}_hand_vertices"]]
    assert np.linalg.norm(hv - bv2, axis=-1).max() < 1e-3
    # only the wrist of that side, its hand pose and the translation changed
    wrist = SMPLX_JOINTS.index(f"{side}_wrist") - 1
    keep = [k for k in range(21) if k != wrist]
    assert torch.allclose(moved["body_pose"].reshape(b, 21, 3)[:, keep], start["body_pose"].reshape(b, 21, 3)[:, keep])


def test_left_hand_is_the_mirror_of_the_right(hands):
    g = torch.Generator().manual_seed(5)
    b = 4
    pose, orient, transl = 0.5 * torch.randn(b, 45, generator=g), torch.randn(b, 3, generator=g), torch.randn(
        b, 3, generator=g)
    right = _np(hands["right"](hand_pose=pose, global_orient=orient, transl=transl).vertices)
    m = torch.tensor([-1.0, 1.0, 1.0])
    left = _np(hands["left"](hand_pose=torch.as_tensor(mirror_axis_angle(pose.numpy())),
                             global_orient=torch.as_tensor(mirror_axis_angle(orient.numpy())),
                             transl=transl * m).vertices)
    assert np.abs(left - right * M).max() < 1e-5
    # opposite winding, so both hands' normals point outwards
    assert np.array_equal(hands["left"].faces, hands["right"].faces[:, [0, 2, 1]])


def test_mirrored_body_pose_gives_mirrored_body(body):
    g = torch.Generator().manual_seed(9)
    full = 0.3 * torch.randn(1, 165, generator=g)
    mf = torch.as_tensor(mirror_full_pose(full.numpy()), dtype=torch.float32)

    def split(fp):
        return {"global_orient": fp[:, :3], "body_pose": fp[:, 3:66], "jaw_pose": fp[:, 66:69],
                "leye_pose": fp[:, 69:72], "reye_pose": fp[:, 72:75], "left_hand_pose": fp[:, 75:120],
                "right_hand_pose": fp[:, 120:165]}

    v = _np(body(**split(full)).vertices[0])
    vm = _np(body(**split(mf)).vertices[0])
    # the stand-in is left/right symmetric: the mirrored pose gives the mirror image (up to vertex relabelling)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(vm).query(v * M)
    assert np.percentile(d, 99) < 2e-3


def test_global_rotations_chain(body):
    fp = torch.zeros(1, 165)
    fp[0, :3] = torch.tensor([0.0, 0.5, 0.0])
    fp[0, 3 * SMPLX_JOINTS.index("right_shoulder") + 2] = 0.3
    g = global_rotations(fp)
    wrist = g[0, SMPLX_JOINTS.index("right_wrist")]
    about_y = torch.linalg.matrix_exp(torch.tensor([[0, 0, 0.5], [0, 0, 0], [-0.5, 0, 0.0]]))
    about_z = torch.linalg.matrix_exp(torch.tensor([[0, -0.3, 0], [0.3, 0, 0], [0, 0, 0.0]]))
    expected = about_y @ about_z
    assert torch.allclose(wrist, expected, atol=1e-4)


# ---------------------------------------------------------------------------------------------- annotations


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn / np.linalg.norm(vn, axis=1, keepdims=True)


def test_palm_direction_points_out_of_the_palm(hands, ann):
    hand = hands["right"]
    a, b = ann["mano"]["palm_direction_vertices"]
    rest = _np(hand().vertices[0])
    d = rest[b] - rest[a]
    d /= np.linalg.norm(d)
    assert d @ np.array([0.0, -1.0, 0.0]) > 0.9  # palms face down in the T-pose
    # closing the hand brings the fingertips to the palm side: along d from the palm
    joints = _np(hand().joints[0, :16])
    fist = _np(hand(hand_pose=torch.as_tensor(hand_poses.fist_pose(joints), dtype=torch.float32)[None]).vertices[0])
    tips = list(ann["mano"]["fingertips"].values())
    assert np.mean((fist[tips] - rest[tips]) @ d) > 0.01
    # the back-of-hand vertex is behind the palm vertex: d runs from the back through the palm
    assert (rest[a] - rest[b]) @ np.array([0.0, 1.0, 0.0]) > 0.01


def test_interaction_vertices_on_the_palm_side(hands, ann):
    hand = hands["right"]
    v = _np(hand().vertices[0])
    n = _normals(v, hand.faces)
    a, b = ann["mano"]["palm_direction_vertices"]
    d = (v[b] - v[a]) / np.linalg.norm(v[b] - v[a])
    ids = ann["mano"]["interaction_vertices"]
    assert len(ids) == 99 and len(set(ids)) == 99
    assert np.all(n[ids] @ d > 0.0) and np.mean(n[ids] @ d) > 0.6
    # spread: over the palm and the fingers, not a clump
    spread = v[ids].max(0) - v[ids].min(0)
    assert spread[0] > 0.12 and spread[2] > 0.06


def test_wrist_ring_and_fingertips(hands, ann):
    hand = hands["right"]
    v = _np(hand().vertices[0])
    ring = ann["mano"]["wrist_ring"]
    assert len(ring) >= 12
    # the ring is the opening at the wrist: all its vertices near the wrist joint plane (the MANO origin)
    assert np.all(np.abs(v[ring, 0]) < 0.03)
    # the cap closes the opening: hand + cap is watertight with outward normals (positive volume), both sides
    import trimesh

    cap = np.array(ann["mano"]["wrist_cap_faces"])
    for side, winding in (("right", [0, 1, 2]), ("left", [0, 2, 1])):
        h = hands[side]
        closed = trimesh.Trimesh(_np(h().vertices[0]), np.concatenate([h.faces, cap[:, winding]]), process=False)
        assert closed.is_watertight and closed.volume > 2e-4  # a hand is a few hundred cm^3
    tips = ann["mano"]["fingertips"]
    assert set(tips) == {"thumb", "index", "middle", "ring", "pinky"}
    assert v[tips["middle"], 0] < v[tips["pinky"], 0] < -0.12  # right hand: fingers along -x, middle the longest
    assert v[tips["thumb"], 2] > v[tips["index"], 2] > v[tips["pinky"], 2]  # thumb side is +z (forward)


@pytest.mark.parametrize("gender", ["neutral", "female", "male"])
def test_gaze_points_forward(gender, ann):
    body = SmplxBody(A.find(f"standin-smplx-{gender}"))
    v = _np(body().vertices[0])
    back, front = ann["smplx"]["gaze_vertices"]
    g = v[front] - v[back]
    assert np.linalg.norm(g) > 0.12
    assert (g / np.linalg.norm(g)) @ np.array([0.0, 0.0, 1.0]) > 0.95
    # and it turns with the head
    pose = torch.zeros(1, 63)
    pose[0, 3 * (SMPLX_JOINTS.index("head") - 1) + 1] = 0.8  # turn about y
    vt = _np(body(body_pose=pose).vertices[0])
    gt = vt[front] - vt[back]
    assert np.arctan2(gt[0], gt[2]) > 0.6


def test_feet_and_simplified_body(body, ann):
    v = _np(body().vertices[0])
    feet = ann["smplx"]["feet_vertices"]
    j = _np(body.rest_joints()[0])
    assert len(feet) > 100
    assert np.all(v[feet, 1] < j[SMPLX_JOINTS.index("left_ankle"), 1] + 1e-6)
    assert (v[feet, 0] > 0).sum() == (v[feet, 0] < 0).sum()
    simp = np.array(ann["smplx"]["simplified_vertices"])
    adj = np.array(ann["smplx"]["simplified_adjacency"])
    assert 550 <= len(simp) <= 650 and len(set(simp.tolist())) == len(simp)
    assert adj.min() >= 0 and adj.max() < len(simp) and np.all(adj[:, 0] < adj[:, 1])
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(len(simp), len(simp)))
    assert connected_components(graph, directed=False)[0] == 1
    # covers the whole body
    assert v[simp, 1].max() - v[simp, 1].min() > 0.95 * (v[:, 1].max() - v[:, 1].min())


def test_extra_joint_vertices_are_where_they_say(body, ann):
    v = _np(body().vertices[0])
    e = ann["smplx"]["extra_joint_vertices"]
    assert set(e) == {k for k, _ in EXTRA_JOINT_KEYS}
    assert v[e["left_eye"], 0] > 0 > v[e["right_eye"], 0] and v[e["left_ear"], 0] > 0.05
    assert v[e["nose"], 2] > v[e["left_eye"], 2]
    assert v[e["left_big_toe"], 2] > v[e["left_heel"], 2] + 0.15
    assert v[e["left_big_toe"], 0] < v[e["left_small_toe"], 0]  # the big toe is medial
