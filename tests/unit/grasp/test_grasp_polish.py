"""The compiled polish steps against torch's autograd of the same loss, and the result of a polish on a sphere."""


import numpy as np
import pytest
import torch
import trimesh

from service.core.bodies import skinning_kernels as K
from service.core.bodies.hand_kernels import compiled_hand
from service.core.geometry.distance_field import ForbiddenGrid, ReceptacleDistanceField
from service.core.geometry.plane_grid import PlaneGrid
from service.core.grasp.adam_steps import adam_polish, vertex_gradient
from service.core.grasp.hand import hand_spec
from tests.helpers.hands import lean_hand

W = dict(pen_margin=0.0008, pen_quadratic=250.0, attract_radius=0.04, attract_target=-0.0004, w_pen=5.0,
         w_attract=2.0, w_dir=100.0, w_receptacle=5.0)


@pytest.fixture(scope="module")
def spec(bundle):
    return hand_spec(bundle)


def _sphere(spec, radius: float = 0.04, gap: float = 0.002) -> PlaneGrid:
    """The plane grid of a sphere ``gap`` in front of the rest hand's palm (at its palm-direction vertex)."""
    with torch.no_grad():
        v = spec.skinned(torch.zeros(1, 3), torch.zeros(1, 45), torch.zeros(1, 3))[0].double().numpy()
    d = v[spec.palm_pair[1]] - v[spec.palm_pair[0]]
    centre = v[spec.palm_pair[1]] + d / np.linalg.norm(d) * (radius + gap)
    s = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    pts, face = trimesh.sample.sample_surface(s, 6000, seed=0)
    return PlaneGrid.from_samples(pts + centre, s.face_normals[face], resolution=0.0025, band=0.04)


def _params(seed: int, curl: float = 0.3):
    """A pose near the rest hand, fingers curled by ``curl`` rad about each joint's z axis (towards the palm)."""
    g = torch.Generator().manual_seed(seed)
    hp = 0.1 * torch.randn(1, 45, generator=g)
    hp.view(1, 15, 3)[..., 2] += curl
    return 0.05 * torch.randn(1, 3, generator=g), hp, 0.003 * torch.randn(1, 3, generator=g)


def _torch_loss(lean, spec, surface, field, mirror, origin, go, hp, tr, target, attract):
    """The polish loss in torch operations (the docstring of service.core.grasp.adam_steps), without the prior."""
    v = lean(go, hp, tr)
    sd, _ = surface(v)
    pen = torch.relu(-sd - W["pen_margin"])
    loss = W["w_pen"] * (pen.sum() + W["pen_quadratic"] * (pen ** 2).sum())
    loss = loss + W["w_attract"] * (attract * torch.relu(sd - W["attract_target"])).sum()
    d = spec.palm_direction(v)
    loss = loss + W["w_dir"] * (1.0 - (d * target).sum())
    if field is not None:
        m = torch.tensor([-1.0, 1.0, 1.0]) if mirror else torch.ones(3)
        loss = loss + W["w_receptacle"] * torch.relu(-field(v * m + torch.as_tensor(origin, dtype=v.dtype))).sum()
    return loss


@pytest.mark.parametrize("case", ["object", "receptacle", "receptacle-mirrored", "correctives"])
def test_compiled_gradient_is_the_autograd_gradient(spec, case):
    """Loss and its gradient in (go, hp, tr), from the vertex terms back through skinning and the kinematic tree,
    as torch's autograd gives them for the same loss."""
    _, lean = lean_hand(spec.right.model, correctives=case == "correctives", seed=1)
    h = compiled_hand(lean)
    surface = _sphere(spec, gap=-0.003)  # pressed 3 mm into the palm
    field, mirror, origin = None, case == "receptacle-mirrored", np.array([0.02, 0.01, -0.01])
    if case.startswith("receptacle"):  # a slab through the hand, in the world frame of the polish
        box = trimesh.creation.box(extents=(0.3, 0.3, 0.02))
        box.apply_translation(np.array([0.06, 0.0, 0.012]) + origin)
        field = ReceptacleDistanceField(box, resolution=0.005)
    target = torch.tensor([0.0, -0.6, -0.8])
    for seed in range(3):
        go, hp, tr = _params(seed)
        with torch.no_grad():
            sd0, _ = surface(lean(go, hp, tr))
        attract = torch.as_tensor(spec.inner) & (sd0[0].abs() < W["attract_radius"])
        assert attract.any() and bool((sd0 < -W["pen_margin"]).any())  # every term of the loss is live
        x = [t.clone().requires_grad_(True) for t in (go, hp, tr)]
        ref = _torch_loss(lean, spec, surface, field, mirror, origin, *x, target, attract.float())
        ref.backward()
        want = torch.cat([t.grad[0] for t in x]).double().numpy()

        nj, nv = len(h.parents), len(h.rest_vertices)
        rot, glob, pos = np.empty((nj, 3, 3)), np.empty((nj, 3, 3)), np.empty((nj, 3))
        v, grad_v = np.empty((nv, 3)), np.empty((nv, 3))
        go_, hp_, tr_ = go[0].double().numpy(), hp[0].double().numpy().reshape(15, 3), tr[0].double().numpy()
        K.posed_vertices(go_, hp_, tr_, *h.arrays(), rot, glob, pos, v)
        chosen = np.zeros(nv, np.bool_)
        f = ForbiddenGrid.of(field, mirror_x=mirror, origin=origin)
        loss = vertex_gradient(v, target.double().numpy(), spec.palm_pair[0], spec.palm_pair[1], spec.inner, chosen,
                               True, *surface.arrays(), *W.values(), *f.arrays(), grad_v)
        np.testing.assert_array_equal(chosen, attract.numpy())
        got = np.empty(51)
        K.params_backward(go_, hp_, *h.arrays(), rot, glob, grad_v, np.empty((nj, 3, 3)), np.empty((nj, 3)),
                          np.empty((nj, 3, 3)), got)
        assert loss == pytest.approx(float(ref.detach()), rel=1e-4, abs=1e-6)
        np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3 * np.abs(want).max())


def test_polish_steps_bring_a_hovering_hand_onto_a_sphere_and_keep_its_palm_direction(spec):
    """Four steps (the service's schedule) on hands a few millimetres off a sphere: more vertices in the contact
    band, few pressed in, the palm direction held on the target."""
    surface = _sphere(spec, gap=0.004)
    go, hp, tr = _params(0)
    with torch.no_grad():
        v = spec.skinned(go, hp, tr)
    target = spec.palm_direction(v)
    lr = np.concatenate([np.full(3, 0.045), np.full(45, 0.12), np.full(3, 0.003)])
    prior = np.concatenate([np.full(48, 0.5), np.full(3, 100.0)])
    out = adam_polish(spec.skinned, spec.palm_pair, spec.inner, surface, go, hp, tr, target, steps=4, lr=lr,
                      prior=prior, final_lr_fraction=0.05, pen_margin=W["pen_margin"],
                      pen_quadratic=W["pen_quadratic"], attract_radius=W["attract_radius"],
                      attract_target=W["attract_target"], w_pen=W["w_pen"], w_attract=W["w_attract"],
                      w_dir=W["w_dir"], w_receptacle=W["w_receptacle"])
    with torch.no_grad():
        sd0, _ = surface(v)
        v1 = spec.skinned(*out)
        sd1, _ = surface(v1)
    band = lambda sd: int(((sd > -0.001) & (sd <= 0.001)).sum())  # noqa: E731
    assert band(sd1) > band(sd0)
    assert int((sd1 <= -0.001).sum()) <= max(int((sd0 <= -0.001).sum()), 20)
    assert float((spec.palm_direction(v1) * target).sum()) > np.cos(np.radians(5.0))


@pytest.mark.slow
def test_warm_up_compiles_the_kernels_that_requests_use():
    """In a fresh process, after :func:`warm_up` a polished grasp (either hand, with a receptacle too)
    compiles nothing more: the warm-up met the same specialisations as requests do."""
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent("""
        import numpy as np, trimesh
        from service.core.grasp import adam_steps, snap
        from service.core.grasp.hand import hand_spec
        from service.core.grasp.pipeline import generate_grasps, warm_up
        from service.core.bundle import ModelBundle
        from service.core.geometry.distance_field import ReceptacleDistanceField
        b = ModelBundle.load(torch_threads=1)
        assert warm_up(b) is not None
        kernels = (snap._snap, adam_steps._adam)
        before = [len(k.signatures) for k in kernels]
        mug = trimesh.creation.cylinder(radius=0.04, height=0.1)
        mug.apply_translation([0.0, 0.0, 0.85])
        shelf = trimesh.creation.box(extents=(0.5, 0.4, 0.02))
        shelf.apply_translation([0.0, 0.0, 0.79])
        for hand in ("right", "left"):
            generate_grasps(b, mug, np.array([[0.0, -1.0, 0.0]]), hand, with_metrics=False,
                                     receptacle_sdf=ReceptacleDistanceField(shelf))
        print(before, [len(k.signatures) for k in kernels])
        assert before == [1, 1] and [len(k.signatures) for k in kernels] == before
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr


def _plane_hand(heights: list[float]):
    """A 'hand' of vertices at these heights over the floor z = 0 (the object is below: signed distance = z), moved
    only by its translation, and that signed distance."""
    from types import SimpleNamespace

    base = torch.zeros(1, len(heights), 3, dtype=torch.float64)
    base[0, :, 2] = torch.tensor(heights, dtype=torch.float64)
    hand = SimpleNamespace(skinned=lambda go, hp, tr: base + tr[:, None])
    return hand, lambda v: (v[..., 2], None)


def test_back_out_lifts_a_sunk_hand_by_the_least_that_leaves_it_shallow_and_touching():
    from service.core.grasp.polish import back_out

    hand, signed = _plane_hand([-0.0205, -0.010, 0.015])
    palm_down = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)  # the palm faces the object below
    steps = np.arange(0.0, 0.0401, 0.002)
    tr = back_out(hand, None, None, torch.zeros(1, 3, dtype=torch.float64), palm_down, signed, steps, 0.003)
    # 18 mm up leaves the deepest vertex 2.5 mm in but none within 1 mm of the surface; 20 mm leaves it touching
    np.testing.assert_allclose(tr.numpy(), [[0.0, 0.0, 0.020]], atol=1e-12)


def test_back_out_leaves_a_shallow_hand_and_never_lifts_one_off_the_object():
    from service.core.grasp.polish import back_out

    steps = np.arange(0.0, 0.0401, 0.002)
    palm_down = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    hand, signed = _plane_hand([-0.002, 0.004])
    tr = back_out(hand, None, None, torch.zeros(1, 3, dtype=torch.float64), palm_down, signed, steps, 0.003)
    assert torch.count_nonzero(tr) == 0
    # a vertex 60 mm in cannot come within 3 mm while another still touches: the shallowest touching offset wins,
    # which keeps the nearest vertex within 1 mm of the surface
    hand, signed = _plane_hand([-0.060, -0.030])
    tr = back_out(hand, None, None, torch.zeros(1, 3, dtype=torch.float64), palm_down, signed, steps, 0.003)
    lifted = float(tr[0, 2])
    assert -0.030 + lifted <= 0.001 and lifted == pytest.approx(0.030, abs=1e-9)


def _box_and_rest_hand(bundle, spec):
    """A 8 × 6 × 10 cm box at (0.3, −0.1, 0.8) m as a grasp object, the rest hand's vertices (network frame) and its
    palm direction."""
    from service.core.grasp.object import GraspObject, bundle_basis

    box = trimesh.creation.box(extents=(0.08, 0.06, 0.10))
    box.apply_translation((0.3, -0.1, 0.8))
    with torch.no_grad():
        rest = spec.skinned(torch.zeros(1, 3), torch.zeros(1, 45), torch.zeros(1, 3))[0].double().numpy()
    d = rest[spec.palm_pair[1]] - rest[spec.palm_pair[0]]
    return box, GraspObject(box, bundle_basis(bundle)), rest, d / np.linalg.norm(d)


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_polish_sees_overlapping_parts_as_one_solid(bundle, side):
    from service.core.grasp.object import GraspObject, bundle_basis
    from tests.helpers.meshes import two_boxes

    obj = GraspObject(two_boxes(0.02), bundle_basis(bundle))  # the first cube's +x face (x = 0.02) lies in the second
    world = np.array([[0.025, 0.0, 0.0], [0.015, 0.0, 0.0], [-0.025, 0.0, 0.0]])
    union = [-0.015, -0.02, 0.005]  # the oracle: the union is a 6 × 4 × 4 cm box from x = −0.02 to 0.04
    plane, _ = obj.plane_distance(side)(torch.as_tensor(obj.to_net(world, side), dtype=torch.float32))
    # (the buried face 5 mm away would put the first point outside, the second 5 mm in)
    np.testing.assert_allclose(plane.numpy(), union, atol=0.003)
    np.testing.assert_allclose(obj.signed_distance(world), union, atol=2e-4)  # and so do the metrics (samples)


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_polish_does_not_extend_an_open_mesh_past_its_edge(bundle, side):
    from service.core.grasp.object import GraspObject, bundle_basis

    box = trimesh.creation.box((0.06, 0.06, 0.06))
    open_back = trimesh.Trimesh(box.vertices, box.faces[box.face_normals[:, 1] > -0.5])  # the −y face removed
    obj = GraspObject(open_back, bundle_basis(bundle))
    assert not obj.sdf.report.watertight
    # 1 cm behind the open back, 5 mm within the +x wall's plane; and a point in the closed end of the box
    world = np.array([[0.025, -0.04, 0.0], [0.0, 0.02, 0.0]])
    exact = obj.signed_distance(world)
    assert exact[0] > 0.005 and exact[1] < -0.005  # the oracle: the winding number's inside test
    plane, _ = obj.plane_distance(side)(torch.as_tensor(obj.to_net(world, side), dtype=torch.float32))
    assert plane[0] > 0.0 and plane[1] < -0.005  # (the wall's plane alone puts the first point 5 mm inside)


@pytest.mark.parametrize("side", ["right", "left"])
def test_touch_in_brings_a_hand_that_touches_nothing_onto_the_object_without_pushing_it_in(bundle, spec, side):
    from service.core.grasp.polish import touch_in

    box, obj, rest, d = _box_and_rest_hand(bundle, spec)
    go, hp = torch.zeros(1, 3), torch.zeros(1, 45)
    # the palm faces the box's centre from 10 cm
    tr = torch.as_tensor(obj.to_net(box.bounds.mean(0), side) - 0.1 * d - rest[spec.palm_pair[1]],
                         dtype=torch.float32)[None]

    def world_sd(t: torch.Tensor) -> np.ndarray:  # the oracle: trimesh's own signed distance (positive inside)
        with torch.no_grad():
            v = spec.skinned(go, hp, t)[0].double().numpy()
        return -trimesh.proximity.signed_distance(box, obj.to_world(v, side))

    assert world_sd(tr).min() > 0.01
    moved = touch_in(spec, obj, side, go, hp, tr, gap_m=0.0005)
    assert 0.0 <= world_sd(moved).min() <= 0.001  # touching now, nothing inside
    np.testing.assert_array_equal(touch_in(spec, obj, side, go, hp, moved, gap_m=0.0005).numpy(), moved.numpy())


@pytest.mark.parametrize("side", ["right", "left"])
def test_touch_in_does_not_move_a_hand_into_the_receptacle(bundle, spec, side):
    from service.core import rotations
    from service.core.grasp.polish import touch_in

    box, obj, _, d = _box_and_rest_hand(bundle, spec)  # its bottom at 0.75 m
    slab = trimesh.creation.box(extents=(0.6, 0.6, 0.04))
    slab.apply_translation((0.3, -0.1, 0.73))  # the shelf it stands on, 0.71–0.75 m
    field = ReceptacleDistanceField(slab, resolution=0.005)
    hp = torch.zeros(1, 45)
    # the palm turned up, facing the box's bottom from under the shelf
    up = np.array([0.0, 0.0, 1.0])  # the network frame's z is the world's, for either hand
    turn = rotations.matrix_to_axis_angle(rotations.shortest_arc(torch.as_tensor(d)[None],
                                                                 torch.as_tensor(up)[None])).float()
    with torch.no_grad():
        turned = spec.skinned(turn, hp, torch.zeros(1, 3))[0].double().numpy()
    below = obj.to_net(box.bounds.mean(0) - [0.0, 0.0, 0.14], side)
    tr = torch.as_tensor(below - turned[spec.palm_pair[1]], dtype=torch.float32)[None]

    def inside_shelf(t: torch.Tensor) -> int:  # the oracle: trimesh's own inside test of the shelf
        with torch.no_grad():
            v = spec.skinned(turn, hp, t)[0].double().numpy()
        return int(slab.contains(obj.to_world(v, side)).sum())

    assert inside_shelf(tr) == 0
    assert inside_shelf(touch_in(spec, obj, side, turn, hp, tr, gap_m=0.0005)) > 0  # straight up: into the shelf
    kept = touch_in(spec, obj, side, turn, hp, tr, gap_m=0.0005, receptacle_sdf=field)
    assert inside_shelf(kept) == 0


def test_release_frees_only_the_hands_sunk_past_its_cap(bundle, spec):
    from service.core.grasp.polish import GRASP_RELEASE_SNAP, release_sunk

    box, obj, rest, d = _box_and_rest_hand(bundle, spec)
    signed = obj.plane_distance("right")
    go, hp = torch.zeros(2, 3), torch.zeros(2, 45)
    face = obj.to_net(box.bounds.mean(0), "right") - 0.03 * d  # 3 cm in front of the box's centre, along the palm
    # hand 0: its palm centre 5 mm past the box's face, so the palm and fingers lie about 15 mm inside;
    # hand 1: the same hand 25 mm back, sunk nowhere
    tr = torch.as_tensor(np.stack([face + 0.005 * d - rest[spec.palm_pair[1]],
                                   face - 0.02 * d - rest[spec.palm_pair[1]]]), dtype=torch.float32)

    def depth_mm(t: torch.Tensor, h: torch.Tensor) -> np.ndarray:  # the oracle: trimesh's signed distance
        with torch.no_grad():
            v = spec.skinned(go, h, t).double().numpy()
        return np.array([1000 * max(0.0, trimesh.proximity.signed_distance(box, obj.to_world(x, "right")).max())
                         for x in v])

    before = depth_mm(tr, hp)
    assert before[0] > 2 * GRASP_RELEASE_SNAP.cap_m * 1000 and before[1] == 0.0
    g2, h2, t2 = release_sunk(spec, signed, go, hp, tr, GRASP_RELEASE_SNAP, ForbiddenGrid.none())
    after = depth_mm(t2, h2)
    assert after[0] <= GRASP_RELEASE_SNAP.cap_m * 1000 + 0.5  # freed (the snap judges depth by the plane grid)
    assert torch.equal(t2[1], tr[1]) and torch.equal(h2[1], hp[1]) and torch.equal(g2, go)  # the other untouched


def test_clear_backs_out_only_the_hands_sunk_past_its_depth_and_leaves_them_touching(bundle, spec):
    from service.core.grasp.polish import GRASP_COARSE_SNAP, GRASP_FINE_SNAP, PolishConfig, clear_sunk

    box, obj, rest, d = _box_and_rest_hand(bundle, spec)
    signed = obj.plane_distance("right")
    go, hp = torch.zeros(2, 3), torch.zeros(2, 45)
    face = obj.to_net(box.bounds.mean(0), "right") - 0.03 * d
    # hand 0 about 15 mm inside the box's face, hand 1 resting on it with its palm centre 1 mm in
    tr = torch.as_tensor(np.stack([face + 0.005 * d - rest[spec.palm_pair[1]],
                                   face - 0.009 * d - rest[spec.palm_pair[1]]]), dtype=torch.float32)

    def signed_mm(t: torch.Tensor, h: torch.Tensor) -> np.ndarray:  # the oracle: trimesh's signed distance
        with torch.no_grad():
            v = spec.skinned(go, h, t).double().numpy()
        return np.stack([-1000 * trimesh.proximity.signed_distance(box, obj.to_world(x, "right")) for x in v])

    c = PolishConfig()
    before = signed_mm(tr, hp)
    assert before[0].min() < -10.0 and -c.clear_depth_m * 1000 < before[1].min() < 0.0
    steps = np.arange(0.0, c.backout_max_m + 1e-9, c.backout_step_m)
    h2, t2 = clear_sunk(spec, signed, go, hp, tr, torch.as_tensor(d, dtype=torch.float32).expand(2, 3), steps,
                        c.clear_depth_m, (*GRASP_COARSE_SNAP, GRASP_FINE_SNAP), ForbiddenGrid.none())
    after = signed_mm(t2, h2)
    assert -c.clear_depth_m * 1000 - 0.5 <= after[0].min() <= 1.0  # out of the box, and still touching it
    assert torch.equal(t2[1], tr[1]) and torch.equal(h2[1], hp[1])  # the shallow hand untouched
