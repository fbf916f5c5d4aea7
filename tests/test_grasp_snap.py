"""The snap against an analytic plane: it must bring a hovering hand onto the surface and lift a pressed-in one."""

import numpy as np
import pytest
import torch

from service.core import grasping
from service.core.bundle import ModelBundle
from service.core.grasp_snap import SnapConfig, joint_levels, snap_grasps


@pytest.fixture(scope="module")
def spec():
    return grasping.hand_spec(ModelBundle.load(torch_threads=1))


def _setup(spec):
    model = spec.right.model
    parents = [int(p) for p in model.parents.tolist()]
    link = model.lbs_weights.detach().numpy().argmax(1)
    go = torch.zeros(1, 3)
    hp = torch.zeros(1, 45)
    hp.reshape(1, 15, 3)[:, :, 2] = 0.15  # a slightly curled hand
    tr = torch.zeros(1, 3)
    v = spec.skinned(go, hp, tr)[0]
    d = spec.palm_direction(v[None])[0]
    return parents, link, go, hp, tr, v, d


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
    parents, link, go, hp, tr, v, d = _setup(spec)
    # the plane just below the palm-most vertex, shifted by gap_mm (positive: the hand hovers above it)
    height = float((v @ d).max()) + gap_mm * 1e-3
    signed = _plane(d, height)
    band0, deep0 = _counts(signed(v)[0])
    go2, hp2, tr2 = snap_grasps(spec.skinned, parents, link, spec.palm_pair, signed, go, hp, tr, SnapConfig())
    band1, deep1 = _counts(signed(spec.skinned(go2, hp2, tr2)[0])[0])
    if expect == "closer":
        assert band1 > band0 + 5 and deep1 <= 2
    else:
        assert deep1 < 0.5 * deep0 and band1 > 0
    assert np.isfinite(hp2.numpy()).all() and torch.equal(go2, go)
