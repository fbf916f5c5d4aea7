"""The snap against an analytic plane: it must bring a hovering hand onto the surface and lift a pressed-in one,
and its compiled posing and receptacle lookup must agree with the torch forwards they stand in for."""

import numpy as np
import pytest
import torch
import trimesh

from service.core.bodies import skinning_kernels as K
from service.core.bodies.hand_kernels import compiled_hand
from service.core.geometry.distance_field import ForbiddenGrid, ReceptacleDistanceField, trilinear
from service.core.geometry.plane_grid import PlaneGrid
from service.core.grasp import snap as S
from service.core.grasp.hand import hand_spec
from service.core.grasp.polish import GRASP_COARSE_SNAP, GRASP_FINE_SNAP
from service.core.grasp.snap import CAP_SCORE, SnapConfig, joint_levels, snap_grasps, vertex_scores
from tests.helpers.hands import lean_hand


@pytest.fixture(scope="module")
def spec(bundle):
    return hand_spec(bundle)


def _setup(spec):
    go = torch.zeros(1, 3)
    hp = torch.zeros(1, 45)
    hp.reshape(1, 15, 3)[:, :, 2] = 0.15  # a slightly curled hand
    tr = torch.zeros(1, 3)
    v = spec.skinned(go, hp, tr)[0]
    d = spec.palm_direction(v[None])[0]
    return go, hp, tr, v, d


def _plane(d: torch.Tensor, height: float) -> PlaneGrid:
    """Half-space {x·d ≥ height}: the object, below the palm (outward normal −d, towards the hand)."""
    return PlaneGrid.half_space(-d.numpy(), -height)


def _counts(sd: torch.Tensor) -> tuple[int, int]:
    return int(((sd > -0.001) & (sd <= 0.001)).sum()), int((sd <= -0.001).sum())


def test_joint_levels_cover_the_tree_once(spec):
    parents = [int(p) for p in spec.right.model.parents.tolist()]
    levels, subtree = joint_levels(parents)
    assert sorted(j for lvl in levels for j in lvl) == list(range(1, len(parents)))
    assert all(set(subtree[j]) >= {j} for j in range(len(parents)))
    assert len(subtree[0]) == len(parents)


@pytest.mark.parametrize("gap_mm, expect", [(1.8, "closer"), (-2.2, "shallower")])
def test_snap_settles_the_hand_on_a_plane(spec, gap_mm, expect):
    go, hp, tr, v, d = _setup(spec)
    # the plane just below the palm-most vertex, shifted by gap_mm (positive: the hand hovers above it)
    height = float((v @ d).max()) + gap_mm * 1e-3
    signed = _plane(d, height)
    band0, deep0 = _counts(signed(v)[0])
    go2, hp2, tr2 = snap_grasps(spec.skinned, spec.palm_pair, signed, go, hp, tr, SnapConfig())
    band1, deep1 = _counts(signed(spec.skinned(go2, hp2, tr2)[0])[0])
    if expect == "closer":
        assert band1 > band0 + 5 and deep1 <= 2
    else:
        assert deep1 < 0.5 * deep0 and band1 > 0
    assert np.isfinite(hp2.numpy()).all() and torch.equal(go2, go)


def test_vertex_scores_count_like_the_metrics():
    """Band (−1, +1] mm: +1; ≥ 1 mm inside: −w_deep; ≥ 2.5 mm: −w_deep − w_deeper; past the cap: marked."""
    c = SnapConfig()
    sd = torch.tensor([0.0015, 0.001, 0.0, -0.00099, -0.001, -0.002, -0.0025, -0.0029, -0.0031])
    got = vertex_scores(sd, band=c.band_m, deeper=c.deeper_m, cap=c.cap_m, w_deep=c.w_deep, w_deeper=c.w_deeper)
    deep = -c.w_deep - c.w_deeper
    want = torch.tensor([0.0, 1.0, 1.0, 1.0, -c.w_deep, -c.w_deep, deep, deep, CAP_SCORE + deep])
    torch.testing.assert_close(got, want)


def test_a_wide_reward_band_brings_a_far_hand_in(spec):
    """A hand 6 mm above the plane: the metric-band snap sees no vertex it could win and stays; a coarse round
    (rewarding vertices up to 10 mm out, with palm shifts of several mm), as the polish runs them, brings the hand
    into contact."""
    go, hp, tr, v, d = _setup(spec)
    signed = _plane(d, float((v @ d).max()) + 0.006)
    fine = snap_grasps(spec.skinned, spec.palm_pair, signed, go, hp, tr, SnapConfig())
    wide = (go, hp, tr)
    for c in (*GRASP_COARSE_SNAP, GRASP_FINE_SNAP):  # the polish's rounds
        wide = snap_grasps(spec.skinned, spec.palm_pair, signed, *wide, c)
    band_fine, _ = _counts(signed(spec.skinned(*fine)[0])[0])
    band_wide, deep_wide = _counts(signed(spec.skinned(*wide)[0])[0])
    assert band_fine == 0
    assert band_wide > 5 and deep_wide <= 2  # measured 8 and 0 (a curled hand on a plane: the palm and knuckles)


def test_half_space_grid_is_the_plane_distance(spec):
    _, _, _, v, d = _setup(spec)
    sd, n = _plane(d, 0.01)(v)
    torch.testing.assert_close(sd, 0.01 - v @ d, atol=1e-6, rtol=0)
    torch.testing.assert_close(n, (-d).expand(v.shape))


@pytest.mark.parametrize("correctives", [False, True])
def test_compiled_posing_matches_the_lean_forward(spec, correctives):
    """The snap and the polish pose vertices themselves: the same vertices as the lean MANO forward, with pose blend
    shapes too (the stand-in has none: given random ones)."""
    _, lean = lean_hand(spec.right.model, correctives=correctives, seed=2)
    h = compiled_hand(lean)
    assert h.pose_dirs.shape[0] == (lean.rest_vertices.shape[0] if correctives else 0)
    g = torch.Generator().manual_seed(5)
    go, hp = torch.randn(4, 3, generator=g), 0.6 * torch.randn(4, 45, generator=g)
    tr = 0.1 * torch.randn(4, 3, generator=g)
    with torch.no_grad():
        ref = lean(go, hp, tr).double().numpy()
    nj, nv = len(h.parents), len(h.rest_vertices)
    rot, glob, pos = np.empty((4, nj, 3, 3)), np.empty((4, nj, 3, 3)), np.empty((4, nj, 3))
    for b in range(4):
        out = np.empty((nv, 3))
        K.posed_vertices(go[b].double().numpy(), hp[b].double().numpy().reshape(15, 3), tr[b].double().numpy(),
                         h.rest_vertices, h.rest_joints, h.parents, h.weight_joints, h.weights, h.pose_dirs,
                         rot[b], glob[b], pos[b], out)
        np.testing.assert_allclose(out, ref[b], atol=2e-6)


def test_forbidden_grid_lookup_is_the_receptacle_field():
    """The snap's trilinear lookup of a receptacle grid gives the field's own (grid_sample) values, inside, outside
    and past the grid's border, in both hands' frames."""
    box = trimesh.creation.box(extents=(0.6, 0.4, 0.05))
    box.apply_translation([0.1, 0.0, 0.7])
    field = ReceptacleDistanceField(box)
    rng = np.random.default_rng(0)
    world = np.vstack([rng.uniform(field.lo - 0.05, field.hi + 0.05, size=(300, 3)),
                       box.vertices + rng.normal(scale=0.004, size=box.vertices.shape)])
    ref = field.signed_distance(world)
    origin = np.array([0.05, -0.02, 0.75])
    for mirror in (False, True):
        local = (world - origin) * (np.array([-1.0, 1.0, 1.0]) if mirror else 1.0)
        got = np.array([trilinear((-x if mirror else x) + origin[0], y + origin[1], z + origin[2], field.values_zyx,
                                     field.lo, 1.0 / field.resolution) for x, y, z in local])
        np.testing.assert_allclose(got, ref, atol=1e-5)
        inside = np.array([S._inside(x, y, z, field.values_zyx, field.lo, 1.0 / field.resolution, mirror, origin)
                           for x, y, z in local])
        assert inside.any() and not inside.all()
        np.testing.assert_array_equal(inside, ref < 0)


def test_forbidden_vertices_score_as_penetrating(spec):
    """A hand 1.8 mm above the object, with a receptacle filling everything beyond 0.5 mm above the object's
    surface: without it the snap brings vertices into the contact band; with it, those vertices would be in the
    receptacle, and it brings in fewer and puts none into the receptacle that were not there."""
    go, hp, tr, v, d = _setup(spec)
    height = float((v @ d).max()) + 0.0018
    plane = _plane(d, height)
    # the receptacle {x·d ≥ height − 0.5 mm} as a grid: its signed distance is (height − 0.5 mm) − x·d
    lo, res = v.numpy().min(0) - 0.03, 0.002
    shape = np.ceil((v.numpy().max(0) + 0.03 - lo) / res).astype(int) + 1
    nodes = np.stack(np.meshgrid(*[lo[a] + res * np.arange(shape[a]) for a in range(3)], indexing="ij"), -1)
    volume = ((height - 0.0005) - nodes @ d.numpy().astype(np.float64)).astype(np.float32).transpose(2, 1, 0).copy()
    forbidden = ForbiddenGrid(volume, lo, 1.0 / res, mirror_x=False, origin=np.zeros(3))
    free = snap_grasps(spec.skinned, spec.palm_pair, plane, go, hp, tr, SnapConfig())
    held = snap_grasps(spec.skinned, spec.palm_pair, plane, go, hp, tr, SnapConfig(), forbidden=forbidden)
    band_free, _ = _counts(plane(spec.skinned(*free)[0])[0])
    band_held, _ = _counts(plane(spec.skinned(*held)[0])[0])
    in_receptacle = lambda p: int((((height - 0.0005) - spec.skinned(*p)[0] @ d) < 0).sum())  # noqa: E731
    assert band_held < band_free
    assert in_receptacle(held) <= in_receptacle((go, hp, tr))
