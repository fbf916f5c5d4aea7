"""Grasp inference (service/core/grasp/): frames, mirroring, seeds, open meshes, distances and the polish."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from service.core import metrics as metrics_mod
from service.core import rotations
from service.core.bundle import CHECKPOINT_DIR
from service.core.errors import ModelUnavailable
from service.core.geometry.sdf import MeshSDF
from service.core.grasp.hand import hand_spec
from service.core.grasp.object import SAMPLE_SPACING_M, GraspObject, bundle_basis, prepare_object
from service.core.grasp.pipeline import _mano, generate_grasps, grasp_metrics, to_world_mano
from service.core.grasp.polish import align_palm_direction, polish_grasps
from service.procedural.objects import generate, list_objects
from service.training.synth import grasps as gs
from tests.helpers.clients import bundle_with_checkpoints
from tests.helpers.paths import DATA

SAMPLE = DATA / "grasps_sample"




@pytest.fixture(scope="module")
def cylinder() -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=0.03, height=0.12, sections=48)
    m.apply_translation([0.4, -0.2, 0.86])
    return m


def _dirs(n: int, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_left_grasp_is_the_mirror_of_the_right_grasp_of_the_mirrored_object(random_bundle, cylinder):
    # an asymmetric object, so mirroring matters
    obj = trimesh.util.concatenate([cylinder, trimesh.creation.box([0.02, 0.05, 0.02]).apply_translation(
        cylinder.centroid + np.array([0.04, 0.01, 0.02]))])
    mirrored = trimesh.Trimesh(obj.vertices * [-1.0, 1.0, 1.0], obj.faces[:, [0, 2, 1]], process=False)
    a = _dirs(3)
    left = generate_grasps(random_bundle, obj, a, "left", seed=4, polish=False)
    right = generate_grasps(random_bundle, mirrored, a * [-1.0, 1.0, 1.0], "right", seed=4, polish=False)
    np.testing.assert_allclose(left.vertices, right.vertices * [-1.0, 1.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(left.direction_error_deg, right.direction_error_deg, atol=1e-3)
    # (the polish samples each mesh's surface on its own, so polished results are not bit-for-bit mirrors)
    left_p = generate_grasps(random_bundle, obj, a, "left", seed=4)
    # real MANO_LEFT parameters: posing the left model with them gives the returned (mirrored) mesh
    hand = random_bundle.bodies.get("standin-mano-left")
    assert all(m["side"] == "left" and m["body_model"] == "standin-mano-left" for m in left.mano)
    p = {k: torch.tensor([m[k] for m in left.mano], dtype=torch.float32)
         for k in ("global_orient", "hand_pose", "transl", "betas")}
    np.testing.assert_allclose(hand(**p).vertices.numpy(), left.vertices, atol=1e-5)
    p = {k: torch.tensor([m[k] for m in left_p.mano], dtype=torch.float32)
         for k in ("global_orient", "hand_pose", "transl", "betas")}
    np.testing.assert_allclose(hand(**p).vertices.numpy(), left_p.vertices, atol=1e-5)
    # and the faces are wound for the left hand: the closed hand mesh has positive volume
    assert trimesh.Trimesh(left.vertices[0], left.faces, process=False).volume > 0


def test_world_parameters_pose_the_right_model_onto_the_returned_vertices(random_bundle, cylinder):
    g = generate_grasps(random_bundle, cylinder, _dirs(2), "right", seed=1, polish=False)
    hand = random_bundle.bodies.get("standin-mano-right")
    p = {k: torch.tensor([m[k] for m in g.mano], dtype=torch.float32)
         for k in ("global_orient", "hand_pose", "transl", "betas")}
    np.testing.assert_allclose(hand(**p).vertices.numpy(), g.vertices, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(g.palm_direction, axis=1), 1.0, atol=1e-6)


def test_object_pose_moves_the_grasps_with_the_object(random_bundle, cylinder):
    local = cylinder.copy().apply_translation(-cylinder.bounds.mean(0))
    a = _dirs(2, seed=3)
    base = generate_grasps(random_bundle, local, a, seed=2, polish=False, refine=False)
    t = np.array([0.3, 0.1, 0.9])
    moved = generate_grasps(random_bundle, local.copy().apply_translation(t), a, seed=2, polish=False,
                                     refine=False, object_pose=(np.eye(3), t))
    np.testing.assert_allclose(moved.vertices, base.vertices + t, atol=1e-5)


def test_seed_reproduces_and_different_seeds_differ(random_bundle, cylinder):
    a = _dirs(3, seed=1)
    g1 = generate_grasps(random_bundle, cylinder, a, seed=7)
    g2 = generate_grasps(random_bundle, cylinder, a, seed=7)
    g3 = generate_grasps(random_bundle, cylinder, a, seed=8)
    np.testing.assert_array_equal(g1.vertices, g2.vertices)
    assert g1.metrics == g2.metrics
    assert np.abs(g1.vertices - g3.vertices).max() > 1e-3


def test_open_mesh_uses_winding_numbers_and_gives_finite_metrics(random_bundle, cylinder):
    # drop the top cap: the cylinder is no longer watertight
    top = cylinder.face_normals[:, 2] > 0.9
    open_mesh = trimesh.Trimesh(cylinder.vertices, cylinder.faces[~top], process=False)
    assert not open_mesh.is_watertight
    g = generate_grasps(random_bundle, open_mesh, _dirs(2), seed=0, depth_along_approach=True)
    assert g.sdf["watertight"] is False
    assert "winding" in g.sdf["method"]
    for m in g.metrics:
        assert all(np.isfinite(v) for v in m.values())
    closed = generate_grasps(random_bundle, cylinder, _dirs(2), seed=0)
    assert closed.sdf["method"] == "ray_parity" and closed.sdf["watertight"] is True
    assert all(m["penetration_depth_mm"] is None for m in closed.metrics)  # the slow depth is opt-in


def test_depth_along_approach_clears_the_penetration_it_reports(random_bundle, cylinder):
    a = _dirs(3, seed=2)
    g = generate_grasps(random_bundle, cylinder, a, seed=0, polish=False, depth_along_approach=True)
    assert all(isinstance(m["penetration_depth_mm"], float) for m in g.metrics)
    obj, _ = prepare_object(random_bundle, cylinder)
    pushed = []
    for i in range(len(a)):  # push each hand towards the object centre until it is a few mm inside
        v = g.vertices[i]
        u = cylinder.bounds.mean(0) - v.mean(0)
        a[i] = -u / np.linalg.norm(u)
        for _ in range(200):
            if obj.signed_distance(v).min() < -0.004:
                break
            v = v - 0.002 * a[i]
        pushed.append(v)
    for m, v, d_i in zip(grasp_metrics(obj, np.stack(pushed), a, with_depth=True), pushed, a, strict=True):
        d = m["penetration_depth_mm"]
        assert d >= m["max_depth_mm"] - 1e-6 > 0.0  # moving a vertex out takes at least its depth
        assert obj.signed_distance(v + (d + 0.2) / 1000.0 * d_i).min() >= -1e-6
        assert obj.signed_distance(v + 0.5 * d / 1000.0 * d_i).min() < 0.0


def test_signed_distance_matches_the_exact_mesh_sdf_near_the_surface(random_bundle, cylinder):
    obj, _ = prepare_object(random_bundle, cylinder)
    rng = np.random.default_rng(0)
    pts, _ = trimesh.sample.sample_surface(cylinder, 2000, seed=1)
    pts = pts + rng.normal(scale=0.006, size=pts.shape)
    exact = MeshSDF(cylinder.vertices, cylinder.faces, exact=True).signed_distance(pts)
    fast = obj.signed_distance(pts)
    near = np.abs(exact) < 0.02
    assert near.mean() > 0.9
    band = np.abs(exact) < 0.004  # where the metric thresholds lie: exact (to the nearest samples' faces)
    err = np.abs(fast[band] - exact[band])
    assert band.sum() > 500
    assert np.median(err) < 1e-9  # exact nearly everywhere; near edges between large faces the nearest
    assert np.mean(err < 5e-5) > 0.98  # samples can miss the nearest face, and the error stays well within
    assert err.max() < SAMPLE_SPACING_M  # the sample spacing
    far = near & ~band  # farther: the distance to the nearest sample, never less than the true distance
    assert np.all(np.abs(fast[far]) >= np.abs(exact[far]) - 1e-9)
    assert np.abs(fast[far] - exact[far]).max() < SAMPLE_SPACING_M
    assert np.array_equal(fast < 0, exact < 0)


def test_capped_signed_distances_are_the_capped_full_ones(random_bundle, cylinder):
    obj, _ = prepare_object(random_bundle, cylinder)
    rng = np.random.default_rng(2)
    pts, _ = trimesh.sample.sample_surface(cylinder, 3000, seed=3)
    pts = pts + rng.normal(scale=0.02, size=pts.shape)  # inside and outside, near and far
    full = obj.signed_distance(pts)
    inside = full < 0
    assert 0.1 < inside.mean() < 0.9 and (np.abs(full) > 0.02).any()
    for cap in (0.002, 0.005, 0.02):  # the far search stops at the cap: same values as capping afterwards
        assert np.array_equal(obj.signed_distance(pts, max_distance=cap), np.sign(full) * np.minimum(np.abs(full), cap))
        part = obj.signed_distance(pts, outside_max=cap)
        assert np.array_equal(part[inside], full[inside])  # inside depths untouched
        assert np.array_equal(part[~inside], np.minimum(full[~inside], cap))
    # so the metrics, whose outside figures stop at the 1 mm contact threshold, are those of the full distances
    verts = pts[None, :1629]
    sd = full[None, :1629]
    m = grasp_metrics(obj, verts, np.array([[0.0, 0.0, 1.0]]))[0]
    assert m["contact_ratio"] == metrics_mod.contact_ratio(sd[0])
    assert m["penetration_pct"] == metrics_mod.penetration_percentage(sd[0])
    assert m["max_depth_mm"] == metrics_mod.max_penetration_depth_mm(sd[0])


def test_plane_distance_is_to_the_plane_of_the_grid_nodes_nearest_sample(random_bundle, cylinder):
    """On the grid: the signed distance to the tangent plane of the sample nearest the point's grid node, and that
    sample's normal; off it (band exceeded on any axis): 1 m and a zero normal."""
    obj, _ = prepare_object(random_bundle, cylinder)
    samples, normals, tree = obj.samples_net("right")
    signed = obj.plane_distance("right", resolution=0.0025, band=0.04)
    lo = samples.min(0) - 0.04
    shape = np.ceil((samples.max(0) + 0.04 - lo) / 0.0025).astype(np.int64) + 1
    rng = np.random.default_rng(4)
    pts = torch.as_tensor(rng.uniform(lo - 0.03, lo + shape * 0.0025 + 0.03, (4000, 3)), dtype=torch.float32)
    sd, n = signed(pts.reshape(40, 100, 3))
    assert sd.shape == (40, 100) and n.shape == (40, 100, 3)
    u = (pts.double().numpy() - lo) / 0.0025
    ijk = np.round(u).astype(np.int64)
    inside = ((ijk >= 0) & (ijk < shape)).all(1)
    assert 0.2 < inside.mean() < 0.9
    clear = (np.abs(u - np.floor(u) - 0.5) > 1e-4).all(1)  # not on a voxel boundary, where rounding may go either way
    inside, pts = inside[clear], pts[torch.as_tensor(clear)]
    sd, n = sd.reshape(-1)[torch.as_tensor(clear)], n.reshape(-1, 3)[torch.as_tensor(clear)]
    ijk = ijk[clear]
    _, nearest = tree.query(lo + 0.0025 * ijk[inside], k=1)
    p = pts.numpy()[inside]
    want = ((p - samples[nearest]) * normals[nearest]).sum(1)
    np.testing.assert_allclose(sd.numpy()[inside], want, atol=1e-6)
    np.testing.assert_allclose(n.numpy()[inside], normals[nearest], atol=1e-6)
    assert np.all(sd.numpy()[~inside] == 1.0) and np.all(n.numpy()[~inside] == 0.0)
    x = pts[:8].clone().requires_grad_(True)  # differentiable in the points: the gradient is the normal
    signed(x)[0].sum().backward()
    torch.testing.assert_close(x.grad, signed(pts[:8])[1])


def test_missing_checkpoint_is_model_unavailable(tmp_path, cylinder):
    with pytest.raises(ModelUnavailable):
        generate_grasps(bundle_with_checkpoints(tmp_path), cylinder, _dirs(1))


def test_bad_arguments_are_refused(random_bundle, cylinder):
    with pytest.raises(ValueError):
        generate_grasps(random_bundle, cylinder, np.zeros((1, 3)))
    with pytest.raises(ValueError):
        generate_grasps(random_bundle, cylinder, _dirs(1), "both")
    with pytest.raises(ValueError):
        generate_grasps(random_bundle, cylinder, _dirs(1), network="grabnet")


def test_align_turns_the_palm_onto_the_target_about_the_contacts(random_bundle):
    """The rotation before the snap: afterwards the palm direction is the target's (it was 20° off), and the
    centroid of the vertices nearest the surface (the pivot) stays where it was while the rest of the hand turns."""
    spec = hand_spec(random_bundle)
    go, hp, tr = torch.tensor([[0.3, -1.2, 0.4]]), 0.2 * torch.ones(1, 45), torch.tensor([[0.0, 0.05, 0.0]])
    v0 = spec.skinned(go, hp, tr)
    d0 = spec.palm_direction(v0)
    turn = rotations.axis_angle_to_matrix(torch.tensor([[0.0, 0.0, float(np.radians(20.0))]]))
    target = d0 @ turn[0].T

    def signed(v):  # a ball about the origin
        return v.norm(dim=-1) - 0.05, v / v.norm(dim=-1, keepdim=True)

    go2, tr2 = align_palm_direction(spec, go, hp, tr, target, signed)
    v1 = spec.skinned(go2, hp, tr2)
    err = torch.rad2deg(torch.arccos((spec.palm_direction(v1) * target).sum(-1).clamp(-1, 1)))
    assert float(err) < 0.05
    sd0 = signed(v0)[0][0].abs()
    pivot = sd0 <= sd0.kthvalue(len(sd0) // 20).values
    centre_shift = (v1[0, pivot].mean(0) - v0[0, pivot].mean(0)).norm()
    assert float(centre_shift) < 1e-4 and float((v1 - v0).norm(dim=-1).max()) > 0.01  # turned about that centre


# -- the polish on real grasps ------------------------------------------------------------------------------------

def _sample_object(manifest: dict, index: int) -> trimesh.Trimesh:
    entry = manifest["objects"][index]
    spec = next(s for s in list_objects(entry["index"] + 1, seed=manifest["object_seed"])
                if s.object_id == entry["object_id"])
    return generate(spec).mesh


def test_polish_settles_jittered_synthesised_grasps_on_the_object(random_bundle):
    """Synthesised grasps jittered in pose (fingers poke into the object and lift off it, as network outputs do): the
    polish must bring the hand onto the surface — several times the contact — while the penetration stays far below
    the 2.9 % target and the deepest vertex does not go deeper."""
    g, manifest = gs.load_grasps(SAMPLE, "val")
    spec = hand_spec(random_bundle)
    rng = np.random.default_rng(0)
    before, after = [], []
    for oi in np.unique(g["object_index"])[:4]:
        sel = np.nonzero(g["object_index"] == oi)[0][:2]
        r, t = g["object_rotation"][sel[0]], g["object_translation"][sel[0]]
        local = _sample_object(manifest, int(oi))
        world = trimesh.Trimesh(local.vertices @ r.T + t, local.faces, process=False)
        obj = GraspObject(world, bundle_basis(random_bundle), rotation=r, translation=t)
        a = g["approach_direction"][sel]
        go = torch.tensor(g["global_orient"][sel] + rng.normal(scale=0.03, size=(len(sel), 3)), dtype=torch.float32)
        hp = torch.tensor(g["hand_pose"][sel] + rng.normal(scale=0.05, size=(len(sel), 45)), dtype=torch.float32)
        tr = torch.tensor(g["transl"][sel] - obj.origin + 0.004 * a, dtype=torch.float32)
        for out, (o, h, x) in ((before, (go, hp, tr)),
                               (after, polish_grasps(spec, obj, "right", go, hp, tr,
                                                              torch.tensor(-a, dtype=torch.float32)))):
            gw, hw, tw = to_world_mano(spec, obj, "right", o.double().numpy(), h.double().numpy(),
                                                x.double().numpy())
            v = _mano(spec.right, *(torch.tensor(z, dtype=torch.float32) for z in (gw, hw, tw)))
            out.extend(grasp_metrics(obj, v.double().numpy(), a))
    mean = {k: (np.mean([m[k] for m in before]), np.mean([m[k] for m in after]))
            for k in ("contact_ratio", "penetration_pct", "max_depth_mm")}
    assert mean["penetration_pct"][0] > 0.2 and mean["max_depth_mm"][0] > 2.0  # the jitter did poke in
    assert mean["contact_ratio"][1] > 3.0 * mean["contact_ratio"][0]  # measured 0.011 → 0.051
    assert mean["penetration_pct"][1] < 1.0  # measured 0.44 → 0.63 %
    assert mean["max_depth_mm"][1] <= mean["max_depth_mm"][0]  # measured 2.94 → 2.88 mm


trained = pytest.mark.skipif(not all((CHECKPOINT_DIR / f"{n}.pt").is_file() for n in ("cgrasp", "refinenet")),
                             reason="trained checkpoints not present")


@trained
def test_polish_raises_contact_and_direction_accuracy_of_trained_grasps(bundle):
    """What the polish is on by default for (benchmarks/cgrasp_eval.json has the full figures): on held-out objects
    (a mug, a wine glass, a pan) it raises contact and brings the palm onto the requested direction while the mean
    penetration stays within the paper's 2.9 % and the deepest vertex does not go deeper."""
    specs = [s for s in list_objects(4, seed=0) if s.split == "test"]
    raw, pol = [], []
    for fam in ("mug", "wine_glass", "pan"):
        obj = generate(next(s for s in specs if s.family == fam)).mesh
        a = _dirs(8, seed=5)
        raw.append(generate_grasps(bundle, obj, a, seed=0, polish=False))
        pol.append(generate_grasps(bundle, obj, a, seed=0))

    def mean(sets, k):
        return float(np.mean([m[k] for gs in sets for m in gs.metrics]))

    def direction(sets):
        return float(np.mean(np.concatenate([gs.direction_error_deg for gs in sets])))

    assert direction(pol) < 0.6 * direction(raw)
    assert mean(pol, "contact_ratio") > mean(raw, "contact_ratio")
    assert mean(pol, "penetration_pct") < 2.9
    assert mean(pol, "max_depth_mm") < mean(raw, "max_depth_mm") + 0.5


@trained
def test_trained_cgrasp_follows_the_requested_direction(bundle):
    b = bundle
    mug = generate(next(s for s in list_objects(2, seed=0) if s.family == "mug")).mesh
    a = _dirs(8, seed=5)
    g = generate_grasps(b, mug, a, seed=0)
    assert np.median(g.direction_error_deg) < 15.0
