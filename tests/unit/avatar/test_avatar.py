"""The rigged avatar GLB, read back as an engine would (tests/helpers/gltf_skin.py, from the specification alone):
its skinned vertices against the smplx library's, with 8 and 4 influences, right and left hands; the skeleton's
names, nesting and rotations; the reach clip (standing start, approach along the reaching direction, last frame =
the returned pose); pose correctives as morph targets on a body that has them; and the Khronos validator."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from service.core.avatar.export import avatar_glb
from service.core.avatar.gltf import Z_UP_TO_Y_UP
from service.core.bodies.joints import SMPLX_JOINTS, SMPLX_PARENTS, WRIST, mirror_full_pose
from service.core.bodies.layout import SMPLX_POSE_PARTS
from service.core.bodies.models import SmplxBody
from tests.helpers.gltf_skin import GlbFile
from tests.helpers.paths import DATA
from tests.helpers.tools import validate_gltf

BODY = "standin-smplx-neutral"
W = Rotation.from_rotvec([np.pi / 2, 0.0, 0.0]).as_matrix()  # the reach data's y-up canonical frame → z-up world


def world_params(body: SmplxBody, index: int, side: str) -> tuple[dict, np.ndarray]:
    """A synthetic CReach reaching body (tests/data) stood in the world (z-up, facing −y) as SMPL-X parameters, and
    its arm direction as the approach direction; the left one is its mirror image."""
    d = np.load(DATA / "reaches_sample/val/val_0000.npz")
    fp, transl, direction = d["fullpose"][index].astype(np.float64), d["transl"][index].astype(np.float64), \
        d["direction"][index].astype(np.float64)
    betas = d["betas"][index].astype(np.float64)
    if side == "left":
        fp = mirror_full_pose(fp)
        transl, direction = transl * [-1, 1, 1], direction * [-1, 1, 1]
    fp = fp.reshape(55, 3)
    fp[0] = Rotation.from_matrix(W @ Rotation.from_rotvec(fp[0]).as_matrix()).as_rotvec()
    pelvis = body.rest_joints(betas)[0, 0].double().numpy()
    params, start = {}, 0
    for name, n in SMPLX_POSE_PARTS:
        params[name] = fp[start:start + n].reshape(-1)
        start += n
    params.update(betas=betas, expression=np.zeros(10), transl=W @ (pelvis + transl) - pelvis)
    return params, W @ direction


def smplx_vertices(body: SmplxBody, params: dict) -> np.ndarray:
    """The smplx library's vertices of the parameters, in glTF's y-up frame."""
    with torch.no_grad():
        v = body(**{k: torch.as_tensor(np.asarray(v)[None], dtype=torch.float32) for k, v in params.items()})
    return v.vertices[0].double().numpy() @ Z_UP_TO_Y_UP.T


@pytest.fixture(scope="module")
def body(bundle) -> SmplxBody:
    return bundle.bodies.get(BODY)


@pytest.fixture(scope="module")
def cup() -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=0.04, height=0.1)


@pytest.fixture(scope="module", params=["right", "left"])
def case(request, body, cup):
    side = request.param
    params, approach = world_params(body, 1, side)
    files = {k: avatar_glb(body, params, side, approach, [("object", cup)], num_influences=k) for k in (8, 4)}
    return {"side": side, "params": params, "approach": approach, "files": files,
            "reference": smplx_vertices(body, params)}


def test_eight_influences_reskin_to_the_smplx_vertices(case):
    f = GlbFile(case["files"][8].data)
    ref = case["reference"]
    static = np.linalg.norm(f.skinned_positions("body") - ref, axis=1)
    end = f.animated_trs(0, 1e9)[0]  # sampled past the end: the last keyframe
    last = np.linalg.norm(f.skinned_positions("body", end) - ref, axis=1)
    assert static.max() <= 1e-3 and last.max() <= 1e-3
    assert case["files"][8].report["skinning"]["vertices_truncated"] == 0  # the stand-in has ≤ 8 weights


def test_four_influences_stay_within_a_tenth_of_a_millimetre_on_average_and_report_their_error(case):
    f = GlbFile(case["files"][4].data)
    err_mm = 1000 * np.linalg.norm(f.skinned_positions("body") - case["reference"], axis=1)
    report = case["files"][4].report["skinning"]
    assert err_mm.mean() <= 0.1
    assert report["influences"] == 4 and report["vertices_truncated"] > 0
    assert report["grasp_error_mm"]["max"] == pytest.approx(err_mm.max(), abs=0.01)
    assert report["grasp_error_mm"]["mean"] == pytest.approx(err_mm.mean(), abs=0.01)
    assert json.loads(json.dumps(f.gltf.asset.extras)) == case["files"][4].report  # the file carries it too
    prim = f.gltf.meshes[f.gltf.nodes[f.node_index("body")].mesh].primitives[0]
    assert getattr(prim.attributes, "JOINTS_1", None) is None and getattr(prim.attributes, "WEIGHTS_1", None) is None


def test_weights_are_normalised_with_unused_slots_on_joint_zero(case):
    for k, file in case["files"].items():
        f = GlbFile(file.data)
        prim = f.gltf.meshes[0].primitives[0]
        w = np.concatenate([f.accessor(getattr(prim.attributes, f"WEIGHTS_{i}")) for i in range(k // 4)], 1)
        j = np.concatenate([f.accessor(getattr(prim.attributes, f"JOINTS_{i}")) for i in range(k // 4)], 1)
        assert np.allclose(w.sum(1), 1.0, atol=1e-6) and (w >= 0).all()
        assert (j[w == 0] == 0).all()
        nonzero = [set(row[wr > 0]) for row, wr in zip(j, w, strict=True)]
        assert all(len(s) == (wr > 0).sum() for s, wr in zip(nonzero, w, strict=True))  # no joint twice


def test_skeleton_is_the_smplx_tree_with_the_returned_rotations(case, body):
    f = GlbFile(case["files"][8].data)
    skin = f.gltf.skins[0]
    names = [f.gltf.nodes[j].name for j in skin.joints]
    assert names == list(SMPLX_JOINTS)
    parent_of = {c: i for i, n in enumerate(f.gltf.nodes) for c in (n.children or [])}
    assert [names.index(f.gltf.nodes[parent_of[j]].name) if f.gltf.nodes[parent_of[j]].name in names else -1
            for j in skin.joints] == list(SMPLX_PARENTS)
    fp = np.concatenate([np.asarray(case["params"][k]).reshape(-1, 3) for k, _ in SMPLX_POSE_PARTS])
    quats = np.array([f.gltf.nodes[j].rotation for j in skin.joints])
    angle = (Rotation.from_quat(quats).inv() * Rotation.from_rotvec(fp)).magnitude()
    assert angle.max() < 1e-6
    # inverse bind matrices undo the rest pose: world(joint at rest) · IBM = identity
    ibm = f.accessor(skin.inverseBindMatrices)
    rest = body.rest_joints(case["params"]["betas"])[0].double().numpy()
    for i in range(len(names)):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = Z_UP_TO_Y_UP, Z_UP_TO_Y_UP @ rest[i]
        assert np.allclose(m @ ibm[i], np.eye(4), atol=1e-5)  # float32 rest joints


def test_the_clip_starts_standing_and_ends_with_the_approach_along_the_reaching_direction(case):
    f = GlbFile(case["files"][8].data)
    anim = f.gltf.animations[0]
    times = f.accessor(anim.samplers[0].input)[:, 0]
    assert anim.name == "reach" and times[0] == 0.0 and (np.diff(times) > 0).all()
    assert 4 <= (len(times) - 1) / times[-1] <= 12  # a few keyframes per second
    first, _ = f.animated_trs(0, 0.0)
    v0 = f.skinned_positions("body", first)
    ref = case["reference"]
    assert v0[:, 1].min() == pytest.approx(ref[:, 1].min(), abs=1e-3)  # feet on the grasp's floor
    pelvis = f.world_matrices(first)[f.node_index("pelvis")]
    assert pelvis[:3, :3] @ [0, 1, 0] == pytest.approx([0, 1, 0], abs=1e-6)  # upright (y-up)
    assert v0[:, 1].max() - v0[:, 1].min() > 1.5  # standing at full height
    # the grasping wrist over the approach keyframes: on the line out of the grasp along the reaching direction
    wrist = f.node_index(SMPLX_JOINTS[WRIST[case["side"]]])
    approach = Z_UP_TO_Y_UP @ case["approach"] / np.linalg.norm(case["approach"])
    end = f.world_matrices(f.trs())[wrist][:3, 3]
    spec = case["files"][8].report["clip"]
    n = round(0.75 * spec["fps"])
    path = np.array([f.world_matrices(f.animated_trs(0, t)[0])[wrist][:3, 3] for t in times[-n - 1:]])
    along = (path - end) @ approach
    off_line = np.linalg.norm((path - end) - np.outer(along, approach), axis=1)
    assert off_line.max() < 2e-3
    assert along[0] == pytest.approx(spec["approach_m"], abs=2e-3) and along[-1] == pytest.approx(0, abs=1e-6)
    assert (np.diff(along) < 0).all()
    # and the hand keeps the grasp's orientation on the way in
    grasp_rot = f.world_matrices(f.trs())[wrist][:3, :3]
    for t in times[-n - 1:]:
        r = f.world_matrices(f.animated_trs(0, t)[0])[wrist][:3, :3]
        assert Rotation.from_matrix(r.T @ grasp_rot).magnitude() < 1e-3


def test_pose_correctives_are_baked_as_morph_targets(bundle, cup, tmp_path):
    """A body whose asset has pose correctives (the stand-in's are zero; official SMPL-X's are not): random
    ``posedirs`` of up to a few centimetres in strong poses."""
    body = SmplxBody(bundle.bodies.asset(BODY))
    g = torch.Generator().manual_seed(0)
    body.model.posedirs.copy_(torch.randn(body.model.posedirs.shape, generator=g) * 2e-3)
    params, approach = world_params(body, 2, "right")
    out = avatar_glb(body, params, "right", approach, [("object", cup)])
    f = GlbFile(out.data)
    ref = smplx_vertices(body, params)
    prim = f.gltf.meshes[0].primitives[0]
    assert 1 <= len(prim.targets) <= 16 and out.report["pose_correctives"]["morph_targets"] == len(prim.targets)
    assert np.linalg.norm(f.skinned_positions("body") - ref, axis=1).max() <= 1e-3
    end, weights = f.animated_trs(0, 1e9)
    assert np.linalg.norm(f.skinned_positions("body", end, weights[f.node_index("body")]) - ref, axis=1).max() <= 1e-3
    without = f.skinned_positions("body", morph_weights=np.zeros(len(prim.targets)))
    assert np.linalg.norm(without - ref, axis=1).max() > 5e-3  # the correctives matter here
    (tmp_path / "correctives.glb").write_bytes(out.data)
    report, = validate_gltf(tmp_path / "correctives.glb")
    assert report["errors"] == 0, report["messages"]


def test_every_avatar_file_passes_the_khronos_validator(case, tmp_path):
    paths = []
    for k, file in case["files"].items():
        paths.append(tmp_path / f"avatar_{case['side']}_{k}.glb")
        paths[-1].write_bytes(file.data)
    for report in validate_gltf(*paths):
        assert report["errors"] == 0, report["messages"]
        assert report["warnings"] == 0, report["messages"]
