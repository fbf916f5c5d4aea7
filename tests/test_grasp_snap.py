"""The snap against an analytic plane: it must bring a hovering hand onto the surface and lift a pressed-in one."""

import numpy as np
import pytest
import torch

from service.core import grasping
from service.core.bundle import ModelBundle
from service.core.grasp_snap import CAP_SCORE, SnapConfig, joint_levels, snap_grasps, vertex_scores


@pytest.fixture(scope="module")
def spec():
    return grasping.hand_spec(ModelBundle.load(torch_threads=1))


def _setup(spec):
    go = torch.zeros(1, 3)
    hp = torch.zeros(1, 45)
    hp.reshape(1, 15, 3)[:, :, 2] = 0.15  # a slightly curled hand
    tr = torch.zeros(1, 3)
    v = spec.skinned(go, hp, tr)[0]
    d = spec.palm_direction(v[None])[0]
    return go, hp, tr, v, d


def _plane(d: torch.Tensor, height: float):
    """Half-space {x·d ≥ height}: the object, below the palm (normal −d, towards the hand)."""
    def signed(p: torch.Tensor):
        sd = height - p @ d
        return sd, (-d).expand(p.shape)
    return signed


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
    for c in (*grasping.COARSE_SNAP, grasping.FINE_SNAP):  # the polish's rounds
        wide = snap_grasps(spec.skinned, spec.palm_pair, signed, *wide, c)
    band_fine, _ = _counts(signed(spec.skinned(*fine)[0])[0])
    band_wide, deep_wide = _counts(signed(spec.skinned(*wide)[0])[0])
    assert band_fine == 0
    assert band_wide > 5 and deep_wide <= 2  # measured 8 and 0 (a curled hand on a plane: the palm and knuckles)
