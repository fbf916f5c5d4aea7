"""Grasp synthesiser (service/training/synth/grasps/): force closure, independent re-checks of accepted grasps
with the exact signed distance, left-hand mirroring, determinism, and the committed sample set."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from service.core.geometry.sdf import MeshSDF
from service.core.rotations import axis_angle_to_matrix
from service.procedural.catalogue import resolve_spec
from service.procedural.objects import generate, list_objects
from service.training.synth import grasps as gs
from tests.helpers.paths import DATA, ROOT

SAMPLE = DATA / "grasps_sample"
SAMPLE_SPLIT = "val"


@pytest.fixture(scope="module")
def hands():
    from service.core.bodies.registry import BodyModels

    bm = BodyModels()
    return bm.get("standin-mano-right"), bm.get("standin-mano-left"), bm.annotations("standin-mano-right")


@pytest.fixture(scope="module")
def sample():
    return gs.load_grasps(SAMPLE, SAMPLE_SPLIT)


def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float32)


def _pose(hand, g: dict, i=slice(None)) -> np.ndarray:
    out = hand(global_orient=_t(g["global_orient"][i]), hand_pose=_t(g["hand_pose"][i]), transl=_t(g["transl"][i]),
               betas=_t(g["betas"][i]))
    return out.vertices.double().numpy()


def _object_mesh(manifest: dict, index: int):
    entry = manifest["objects"][index]
    obj = generate(resolve_spec(entry["object_id"], manifest["object_seed"]))
    assert obj.content_hash() == entry["content_sha256"]
    return obj.mesh


# -- the object's distance grid --------------------------------------------------------------------------------


@pytest.mark.parametrize("family", ["box", "torus"])
def test_sdf_grid_is_near_exact_by_the_surface_and_signs_inside(family):
    """Within 3 mm of the surface the grid (exact at its nodes there) is within 0.3 mm of the exact signed
    distance but next to edges (where trilinear interpolation rounds the kink off); points 6 mm out read
    positive, normals point outwards."""
    spec = next(s for s in list_objects(2) if s.family == family)
    mesh = generate(spec).mesh
    exact = MeshSDF(mesh.vertices, mesh.faces)
    grid = gs.SDFGrid(mesh, exact=exact)
    rng = np.random.default_rng(0)
    pts, fid = __import__("trimesh").sample.sample_surface(mesh, 3000, seed=1)
    offsets = rng.uniform(-0.003, 0.003, size=len(pts))
    q = pts + offsets[:, None] * mesh.face_normals[fid]
    d = grid(_t(q)).numpy()
    err = np.abs(d - exact.signed_distance(q))
    assert np.quantile(err, 0.95) < 3e-4 and err.max() < 2e-3
    deep = pts + 0.006 * mesh.face_normals[fid]
    assert np.mean(grid(_t(deep)).numpy() > 0.004) > 0.99
    n = grid.normal(_t(pts)).numpy()
    cos = (n * mesh.face_normals[fid]).sum(1)
    assert np.mean(cos > 0.9) > 0.9 and np.mean(cos > 0.5) > 0.99


# -- force closure ----------------------------------------------------------------------------------------------

def test_force_closure_accepts_two_antipodal_pairs_on_a_box():
    # two contacts on each of the faces x = ±3 cm, outward normals ±x
    p = np.array([[0.03, 0.01, 0.01], [0.03, -0.01, -0.01], [-0.03, 0.01, -0.01], [-0.03, -0.01, 0.01]])
    n = np.array([[1.0, 0, 0], [1, 0, 0], [-1, 0, 0], [-1, 0, 0]])
    closed, eps = gs.force_closure(p, n, friction=0.5)
    assert closed and eps > 0.05


def test_force_closure_accepts_three_fingers_around_a_cylinder():
    a = np.deg2rad([0.0, 120.0, 240.0])
    p = 0.03 * np.stack([np.cos(a), np.sin(a), np.zeros(3)], 1)
    assert gs.force_closure(p, p / 0.03, friction=0.5)[0]


def test_force_closure_rejects_one_sided_and_frictionless_grasps():
    p = np.array([[0.03, 0.01, 0.01], [0.03, -0.01, -0.01], [0.03, 0.01, -0.01], [0.03, -0.01, 0.01]])
    n = np.tile([1.0, 0, 0], (4, 1))
    assert not gs.force_closure(p, n, friction=0.5)[0]  # every contact pushes the same way
    pa = np.array([[0.03, 0, 0], [-0.03, 0, 0]])
    na = np.array([[1.0, 0, 0], [-1, 0, 0]])
    assert not gs.force_closure(pa, na, friction=0.5)[0]  # two point contacts cannot resist a twist about their line
    # three contacts in a 90° arc of a cylinder: the friction cones (26.6°) cannot close the gap
    a = np.deg2rad([0.0, 45.0, 90.0])
    pc = 0.03 * np.stack([np.cos(a), np.sin(a), np.zeros(3)], 1)
    assert not gs.force_closure(pc, pc / 0.03, friction=0.5)[0]


def test_mesh_normals_closest_points_and_edge_bisector():
    import trimesh

    box = trimesh.creation.box((0.1, 0.1, 0.1))
    nm = gs.MeshNormals(box)
    q, n = nm.closest(np.array([[0.0, 0.0, 0.08], [0.01, 0.02, -0.2], [0.07, 0.0, 0.07]]))
    assert np.allclose(q[0], [0, 0, 0.05]) and np.allclose(q[1], [0.01, 0.02, -0.05])
    assert np.allclose(q[2], [0.05, 0.0, 0.05], atol=1e-9)
    assert n[0] @ [0, 0, 1] > 0.5 and n[2] @ np.array([1, 0, 1]) / np.sqrt(2) > 0.95  # edge: about the bisector


# -- the committed sample set -----------------------------------------------------------------------------------

def test_sample_set_loads_and_matches_its_manifest(sample):
    g, manifest = sample
    n = manifest["count"]
    assert n >= 20 and n == sum(s["count"] for s in manifest["shards"]) == len(g["global_orient"])
    assert sum(o["accepted"] for o in manifest["objects"]) == n
    assert manifest["n_objects"] == len(manifest["objects"])
    assert 0 < manifest["acceptance_rate"] <= 1 and manifest["seed"] == 7
    assert g["hand_pose"].shape == (n, 45) and g["interaction"].shape == (n, 99, 3) and g["betas"].shape == (n, 10)
    assert g["object_index"].max() < len(manifest["objects"])
    assert np.allclose(np.linalg.norm(g["palm_direction"], axis=1), 1, atol=1e-5)
    assert all(o["split"] == SAMPLE_SPLIT for o in manifest["objects"])
    size = sum((SAMPLE / s["path"]).stat().st_size for s in manifest["shards"])
    assert size < 2_000_000


def _local(g: dict, v: np.ndarray, i: int) -> np.ndarray:
    """Hand vertices of grasp i taken back into its object's canonical frame (world = R·v + t)."""
    return (v - g["object_translation"][i]) @ g["object_rotation"][i]


def _distance_bound(sdf: MeshSDF, mesh, pts: np.ndarray) -> np.ndarray:
    """A signed lower bound of the distance: inside (MeshSDF's test) ≤ 0, outside the distance to the nearest mesh
    vertex minus the longest edge (no surface point can be closer)."""
    from scipy.spatial import cKDTree

    inside = sdf.contains(pts)
    d_vertex, _ = cKDTree(mesh.vertices).query(pts)
    lower = np.maximum(d_vertex - mesh.edges_unique_length.max(), 0.0)
    return np.where(inside, -lower, lower)


def _signed_distance_near(sdf: MeshSDF, mesh, pts: np.ndarray, band: float = 0.002) -> np.ndarray:
    """MeshSDF signed distances, exact wherever a point is inside or may be within ``band`` of the surface, +inf
    elsewhere (enough for penetration and 1 mm contacts; saves evaluating the far side of the hand)."""
    bound = _distance_bound(sdf, mesh, pts)
    near = bound < band
    out = np.full(len(pts), np.inf)
    out[near] = sdf.signed_distance(pts[near])
    return out


def test_sample_set_palm_direction_and_interaction_field_follow_the_hand(sample, hands):
    g, manifest = sample
    right, _, ann = hands
    v = _pose(right, g)
    a, b = ann["mano"]["palm_direction_vertices"]
    d = v[:, b] - v[:, a]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.allclose(d, g["palm_direction"], atol=1e-4)
    # interaction field: hand vertex − nearest object point, so its length is the unsigned distance
    ids = np.asarray(ann["mano"]["interaction_vertices"])
    for oi in np.unique(g["object_index"])[:3]:
        mesh = _object_mesh(manifest, int(oi))
        sdf = MeshSDF(mesh.vertices, mesh.faces)
        for i in np.nonzero(g["object_index"] == oi)[0][:2]:
            dist = sdf.unsigned_distance(_local(g, v[i], i)[ids])
            assert np.allclose(np.linalg.norm(g["interaction"][i], axis=1), dist, atol=1.5e-3)


def test_sample_grasps_pass_an_independent_recheck(sample, hands):
    """Re-pose every grasp from its MANO parameters, undo its object pose, and check the acceptance criteria with
    MeshSDF directly: max penetration ≤ 2 mm, the thumb and ≥ 2 more fingers within 1 mm."""
    g, manifest = sample
    right, _, _ = hands
    v = _pose(right, g)
    joint = right.model.lbs_weights.detach().numpy().argmax(1)
    finger = {f: np.isin(joint, ids) for f, ids in gs.FINGER_JOINTS.items()}
    for i in range(len(v)):
        r = g["object_rotation"][i]
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-5) and abs(np.linalg.det(r) - 1) < 1e-5
    subset = np.arange(len(v))
    for oi in np.unique(g["object_index"][subset]):
        mesh = _object_mesh(manifest, int(oi))
        sdf = MeshSDF(mesh.vertices, mesh.faces)
        for i in subset[g["object_index"][subset] == oi]:
            sd = _signed_distance_near(sdf, mesh, _local(g, v[i], i))
            assert -sd.min() <= gs.MAX_PENETRATION_M + 1e-6, f"grasp {i} penetrates {-sd.min() * 1e3:.2f} mm"
            assert g["max_penetration_m"][i] >= -min(sd.min(), 0.0) - 1e-5  # recorded: vertices and face centroids
            touching = {f for f, m in finger.items() if (sd[m] <= gs.CONTACT_M).any()}
            assert "thumb" in touching and len(touching - {"thumb"}) >= 2, f"grasp {i}: {touching}"
    # the palm faces the object: palm direction close to −approach direction (DESIGN §3)
    cos = -(g["palm_direction"] * g["approach_direction"]).sum(1)
    assert np.all(cos > np.cos(np.deg2rad(45))) and np.median(cos) > np.cos(np.deg2rad(15))


def test_checker_rejects_a_hand_pushed_into_the_object_or_pulled_away(sample, hands):
    g, manifest = sample
    right, _, _ = hands
    synth = gs.GraspSynthesizer(config=gs.GraspSynthConfig())
    i = int(np.argmax(g["fc_epsilon"]))  # the clearest force closure: robust to resampled normals
    mesh = _object_mesh(manifest, int(g["object_index"][i]))
    r = g["object_rotation"][i]
    mesh.vertices = mesh.vertices @ r.T + g["object_translation"][i]
    exact = MeshSDF(mesh.vertices, mesh.faces)
    surface = gs.MeshNormals(mesh)
    v = _pose(right, g, slice(i, i + 1))[0]

    def check(hand):
        pts = np.concatenate([hand, hand[right.faces].mean(1)])
        return synth.check(hand, exact, surface, approx=_distance_bound(exact, mesh, pts))

    ok = check(v)
    assert ok["penetration_ok"] and ok["contact_ok"] and ok["force_closure"]
    assert abs(ok["fc_epsilon"] - g["fc_epsilon"][i]) < 0.01  # the same test in the posed frame
    pushed = check(v + 0.01 * g["palm_direction"][i])  # 1 cm further towards the object
    assert not pushed["penetration_ok"]
    away = check(v - 0.05 * g["palm_direction"][i])  # 5 cm back
    assert not away["contact_ok"] and not away["force_closure"]


# -- mirroring ------------------------------------------------------------------------------------------------------

def test_left_grasp_is_the_mirrored_right_mesh(sample, hands):
    g, _ = sample
    right, left, _ = hands
    vr = _pose(right, g)
    m = gs.mirror_grasp(g["global_orient"], g["hand_pose"], g["transl"])
    vl = left(global_orient=_t(m["global_orient"]), hand_pose=_t(m["hand_pose"]), transl=_t(m["transl"])).vertices
    assert np.abs(vl.double().numpy() - vr * np.array([-1.0, 1.0, 1.0])).max() < 1e-5
    # and it is really a left hand: the right model with the same parameters does not give the mirror
    vr2 = _pose(right, {**m, "betas": g["betas"]})
    assert np.abs(vr2 - vr * np.array([-1.0, 1.0, 1.0])).max() > 0.01


def test_transform_mano_moves_the_hand_rigidly(hands):
    right, _, _ = hands
    rng = np.random.default_rng(0)
    go, tr, hp = rng.normal(size=3) * 0.5, rng.normal(size=3) * 0.1, rng.normal(size=45) * 0.2
    rot = axis_angle_to_matrix(rng.normal(size=3))
    t = rng.normal(size=3) * 0.1
    j0 = right(betas=torch.zeros(1, 10)).joints[0, 0].double().numpy()
    go2, tr2 = gs.transform_mano(go, tr, rot, t, j0)
    v = _pose(right, {"global_orient": go[None], "hand_pose": hp[None], "transl": tr[None], "betas": np.zeros((1, 10))})
    v2 = _pose(right, {"global_orient": go2[None], "hand_pose": hp[None], "transl": tr2[None],
                       "betas": np.zeros((1, 10))})
    assert np.abs(v[0] @ rot.T + t - v2[0]).max() < 1e-5


def test_in_object_frame_undoes_the_recorded_pose_of_the_object(hands):
    from service.training.synth.grasps.frames import in_object_frame

    right, _, _ = hands
    rng = np.random.default_rng(1)
    n = 3
    rot = np.stack([axis_angle_to_matrix(rng.normal(size=3)) for _ in range(n)])
    grasps = {"global_orient": rng.normal(size=(n, 3)) * 0.5, "transl": rng.normal(size=(n, 3)) * 0.1,
              "object_rotation": rot, "object_translation": rng.normal(size=(n, 3)) * 0.1,
              "palm_direction": rng.normal(size=(n, 3))}
    hp = rng.normal(size=(n, 45)) * 0.2
    j0 = right(betas=torch.zeros(1, 10)).joints[0, 0].double().numpy()
    go, tr, palm = in_object_frame(grasps, np.arange(n), j0)
    world = _pose(right, {"global_orient": grasps["global_orient"], "hand_pose": hp, "transl": grasps["transl"],
                          "betas": np.zeros((n, 10))})
    local = _pose(right, {"global_orient": go, "hand_pose": hp, "transl": tr, "betas": np.zeros((n, 10))})
    t = grasps["object_translation"]
    # world = R·local + t, for the hand and for its palm direction
    assert np.abs(np.einsum("nij,nvj->nvi", rot, local) + t[:, None] - world).max() < 1e-5
    assert np.abs(np.einsum("nij,nj->ni", rot, palm) - grasps["palm_direction"]).max() < 1e-9


# -- live synthesis: determinism, the writer, the CLI ------------------------------------------------------------

TINY = gs.GraspSynthConfig(candidates=16, max_rounds=1, iterations=45, close_steps=12, grid_cells=36)


def test_same_seed_same_output(tmp_path):
    """The same seed gives byte-identical shards (one torus, a small configuration)."""
    runs = [gs.synthesize_dataset(tmp_path / name, 1, 2, split="train", seed=2, config=TINY, families=["torus"])
            for name in ("a", "b")]
    a, b = runs
    assert a["candidates"] == b["candidates"] > 0 and a["rejected"] == b["rejected"] and a["count"] == b["count"]
    assert a["count"] > 0, "the configuration should accept a grasp on this torus"
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    manifest = json.loads((tmp_path / "a" / "manifest_train.json").read_text())
    assert manifest["count"] == a["count"] and manifest["complete"] and manifest["objects"][0]["family"] == "torus"
    g, _ = gs.load_grasps(tmp_path / "a", "train")
    assert len(g["global_orient"]) == a["count"]


def test_select_objects_round_robin_and_split():
    specs = gs.select_objects(20, "test")
    assert len(specs) == 20 and all(s.split == "test" for s in specs)
    assert len({s.family for s in specs}) >= 10
    assert [s.object_id for s in specs] == [s.object_id for s in gs.select_objects(20, "test")]


def test_cli_has_the_synth_grasps_command():
    from service.cli import main

    res = CliRunner().invoke(main, ["synth", "grasps", "--help"])
    assert res.exit_code == 0 and "--per-object" in res.output and "--split" in res.output


def test_committed_datasets_load_and_match_their_manifests():
    root = ROOT / "datasets" / "grasps"
    if not (root / "manifest_train.json").is_file():
        pytest.skip("no committed grasp sets")
    for split in ("train", "val", "test"):
        g, manifest = gs.load_grasps(root, split)  # checks every shard's sha256 and count
        assert manifest["split"] == split and len(g["global_orient"]) == manifest["count"] > 0
        assert all(o["split"] == split for o in manifest["objects"])
        assert g["max_penetration_m"].max() <= gs.MAX_PENETRATION_M + 1e-6 and g["contact_fingers"][:, 4].all()
        assert all((root / s["path"]).stat().st_size < 20_000_000 for s in manifest["shards"])


def test_shards_are_disjoint_resumable_and_indexed(tmp_path):
    """Shards never share an object; a finished shard is skipped on a rerun, a damaged one made again; the index
    gathers them into a manifest that load_grasps reads with each grasp pointing at its own object."""
    from service.training.synth.grasps import shards as sh

    fams = ["torus", "box"]
    a, b = (sh.shard_specs(k, 3, families=fams) for k in (0, 1))
    assert a and b and not {s.object_id for s in a} & {s.object_id for s in b}
    assert all(s.split == "train" and s.family in fams for s in a + b)
    made = sh.synthesize_shards(tmp_path, range(2), 3, 2, config=TINY, families=fams)
    assert made == [0, 1]
    first = sh.finished_shard(tmp_path, "train", 0)
    assert first is not None and [o["object_id"] for o in first["objects"]] == [s.object_id for s in a]
    assert sh.synthesize_shards(tmp_path, range(2), 3, 2, config=TINY, families=fams) == []
    full = [k for k in range(2) if sh.finished_shard(tmp_path, "train", k)["count"]]
    assert full, "the tiny configuration should accept grasps on these objects"
    npz, _ = sh.shard_paths(tmp_path, "train", full[-1])
    npz.write_bytes(npz.read_bytes()[:-10])
    assert sh.finished_shard(tmp_path, "train", full[-1]) is None
    assert sh.synthesize_shards(tmp_path, range(2), 3, 2, config=TINY, families=fams) == [full[-1]]
    manifest = sh.index_shards(tmp_path)
    assert manifest["count"] == sum(sh.finished_shard(tmp_path, "train", k)["count"] for k in range(2)) > 0
    g, m = gs.load_grasps(tmp_path, "train")
    assert len(g["global_orient"]) == m["count"] and m["n_objects"] == len(a) + len(b)
    counts = np.bincount(g["object_index"], minlength=m["n_objects"])
    assert counts.tolist() == [o["accepted"] for o in m["objects"]]
    assert m["n_objects_with_grasps"] == int((counts > 0).sum())


def test_committed_shard_set_loads_and_its_objects_resolve():
    """The large set made in shards (datasets/grasps_v2): every shard matches the index, every grasp meets the
    acceptance criteria, and sampled objects rebuild to the content they were synthesised on."""
    root = ROOT / "datasets" / "grasps_v2"
    if not (root / "manifest_train.json").is_file():
        pytest.skip("no committed shard set")
    g, manifest = gs.load_grasps(root, "train")  # checks every shard's sha256 and count
    assert len(g["global_orient"]) == manifest["count"] > 0 and manifest["complete"]
    assert g["max_penetration_m"].max() <= gs.MAX_PENETRATION_M + 1e-6 and g["contact_fingers"][:, 4].all()
    counts = np.bincount(g["object_index"], minlength=manifest["n_objects"])
    assert counts.tolist() == [o["accepted"] for o in manifest["objects"]]
    assert manifest["n_objects_with_grasps"] == int((counts > 0).sum())
    ids = [o["object_id"] for o in manifest["objects"]]
    assert len(set(ids)) == len(ids) and all(o["split"] == "train" for o in manifest["objects"])
    for i in np.random.default_rng(0).choice(len(ids), size=3, replace=False):
        _object_mesh(manifest, int(i))  # asserts the content hash
    assert all((root / s["path"]).stat().st_size < 20_000_000 for s in manifest["shards"])
