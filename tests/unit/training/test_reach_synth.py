"""Reaching-pose synthesiser (issue 5 item 1): the committed sample set and fresh batches, re-checked independently.

The checks here pose the stored parameters with the ``smplx`` library directly and measure with their own code
(numpy volume centroid, scipy convex hull), not with the synthesiser's helpers.
"""

from __future__ import annotations

import functools
import json
import warnings

import numpy as np
import pytest
import smplx
import torch
from scipy.spatial import ConvexHull, cKDTree

from service.core.bodies.joints import smplx_mirror_permutation
from service.training.synth import reaches as rs
from tests.helpers.paths import ROOT

SAMPLE = ROOT / "tests" / "data" / "reaches_sample"
STANDIN = ROOT / "models" / "bodies" / "standin"
GENDERS = ("female", "male")


@pytest.fixture(scope="module")
def sample() -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    manifest = json.loads((SAMPLE / "manifest.json").read_text())
    splits = {}
    for name, info in manifest["splits"].items():
        parts = [dict(np.load(SAMPLE / s["file"])) for s in info["shards"]]
        splits[name] = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    return manifest, splits


def _all(splits) -> dict[str, np.ndarray]:
    parts = [s for s in splits.values() if s]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@functools.cache
def _smplx(gender: str):
    """The smplx library's own SMPL-X model of the stand-in (an independent oracle), built once per gender."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return smplx.create(str(STANDIN), model_type="smplx", gender=gender, num_betas=10, ext="npz",
                            use_pca=False, flat_hand_mean=True, batch_size=1)


def _pose(gender: str, fullpose: np.ndarray, transl: np.ndarray, betas: np.ndarray):
    """Vertices and the 55 joints of records, posed by smplx itself (float64 numpy)."""
    model = _smplx(gender)
    n = len(fullpose)
    model.batch_size = n
    fp = torch.as_tensor(fullpose, dtype=torch.float32)
    with torch.no_grad():
        out = model(betas=torch.as_tensor(betas, dtype=torch.float32), global_orient=fp[:, :3],
                    body_pose=fp[:, 3:66], jaw_pose=fp[:, 66:69], leye_pose=fp[:, 69:72], reye_pose=fp[:, 72:75],
                    left_hand_pose=fp[:, 75:120], right_hand_pose=fp[:, 120:165],
                    transl=torch.as_tensor(transl, dtype=torch.float32), expression=torch.zeros(n, 10))
    return out.vertices.double().numpy(), out.joints[:, :55].double().numpy(), np.asarray(model.faces, np.int64)


def _centroid(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c))
    return (vol[:, None] * (a + b + c)).sum(0) / (4.0 * vol.sum())


def _inside_support(v: np.ndarray, com: np.ndarray, contact: float = 0.015) -> bool:
    pts = v[v[:, 1] < v[:, 1].min() + contact][:, [0, 2]]
    hull = ConvexHull(pts)
    return bool(np.all(hull.equations[:, :2] @ com[[0, 2]] + hull.equations[:, 2] <= 1e-9))


def independent_check(rec: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per record: wrist error (m), arm-direction error (deg), lowest vertex y, support flag, wrist x/z."""
    n = len(rec["height"])
    out = {"wrist": np.zeros(n), "direction": np.zeros(n), "lowest": np.zeros(n), "balanced": np.zeros(n, bool),
           "wrist_xz": np.zeros(n)}
    for g, name in enumerate(GENDERS):
        idx = np.nonzero(rec["gender"] == g)[0]
        if not len(idx):
            continue
        v, j, f = _pose(name, rec["fullpose"][idx], rec["transl"][idx], rec["betas"][idx])
        left = rec["grasp_type"][idx] == 1
        ar = np.arange(len(idx))
        wrist = j[ar, np.where(left, 20, 21)]
        elbow = j[ar, np.where(left, 18, 19)]
        target = np.stack([np.zeros(len(idx)), rec["target_height"][idx], np.zeros(len(idx))], 1)
        out["wrist"][idx] = np.linalg.norm(wrist - target, axis=1)
        out["wrist_xz"][idx] = np.linalg.norm(wrist[:, [0, 2]], axis=1)
        d = (elbow - wrist) / np.linalg.norm(elbow - wrist, axis=1, keepdims=True)
        out["direction"][idx] = np.degrees(np.arccos(np.clip((d * rec["target_direction"][idx]).sum(1), -1, 1)))
        out["lowest"][idx] = v[..., 1].min(1)
        out["balanced"][idx] = [_inside_support(v[k], _centroid(v[k], f)) for k in range(len(idx))]
    return out


# ---------------------------------------------------------------------------------------------------------------


def test_sample_set_loads_and_matches_its_manifest(sample):
    manifest, splits = sample
    assert manifest["count"] == sum(s["count"] for s in manifest["splits"].values()) > 0
    fields = manifest["fields"]
    assert list(fields) == list(rs.RECORD_FIELDS)
    total = 0
    for name, info in manifest["splits"].items():
        rec = splits[name]
        n = len(rec["height"]) if rec else 0
        total += n
        assert n == info["count"] == sum(s["records"] for s in info["shards"])
        if not n:
            continue
        for k, shape in fields.items():
            assert rec[k].shape == (n, *shape), k
        assert info["right"] == int((rec["grasp_type"] == 0).sum())
        assert info["left"] == int((rec["grasp_type"] == 1).sum())
        assert info["right"] == info["left"]  # every right reach has its mirror
        bands = rs.height_band(rec["height"])
        assert info["bands"] == {b[2]: int((bands == i).sum()) for i, b in enumerate(rs.HEIGHT_BANDS)}
        # CReach's decoder condition, in the research notes' order: height, direction, betas, grasp type
        cond = np.concatenate([rec["height"][:, None], rec["direction"], rec["betas"],
                               rec["grasp_type"][:, None].astype(np.float32)], 1)
        np.testing.assert_array_equal(rec["condition"], cond)
        np.testing.assert_allclose(rec["transl_rel"], rec["transl"] - rec["wrist"], atol=1e-6)
    assert total == manifest["count"]
    # held-out splits are disjoint by target
    ids = [set(splits[s]["target_id"].tolist()) for s in splits if splits[s]]
    assert sum(len(i) for i in ids) == len(set().union(*ids))
    assert manifest["acceptance"]["candidates"] >= manifest["acceptance"]["passed"] > 0
    assert manifest["seed"] == 1 and "synth reaches" in manifest["command"]


def test_sample_reaches_meet_the_criteria_when_posed_with_smplx(sample):
    _, splits = sample
    rec = _all(splits)
    res = independent_check(rec)
    assert res["wrist"].max() <= 0.01
    assert res["direction"].max() <= 3.0
    assert np.abs(res["lowest"]).max() <= 1e-3  # lowest vertex on the floor y = 0
    assert res["wrist_xz"].max() <= 1e-3  # canonical frame: the wrist at x = z = 0
    assert res["balanced"].all()
    # stored figures agree with the independent ones
    np.testing.assert_allclose(rec["wrist_error"], res["wrist"], atol=2e-4)
    np.testing.assert_allclose(rec["direction_error_deg"], res["direction"], atol=0.05)
    # canonical facing: the root's local z axis projects onto +z
    from service.core.rotations import axis_angle_to_matrix

    fz = axis_angle_to_matrix(rec["fullpose"][:, :3].astype(np.float64))[:, :, 2]
    assert np.abs(np.degrees(np.arctan2(fz[:, 0], fz[:, 2]))).max() < 0.1


def test_the_independent_check_catches_bad_records(sample):
    _, splits = sample
    rec = {k: v[:4].copy() for k, v in splits["train"].items()}
    moved = {k: v.copy() for k, v in rec.items()}
    moved["transl"][:, 0] += 0.02          # wrist 2 cm off
    moved["transl"][:, 1] += 0.05          # floating
    res = independent_check(moved)
    assert (res["wrist"] > 0.01).all()
    assert (res["lowest"] > 0.049).all()
    bent = {k: v.copy() for k, v in rec.items()}
    bent["fullpose"][:, 60:63] += 0.3      # right elbow joint turned: arm direction off for right reaches
    bent["fullpose"][:, 57:60] -= 0.3      # and the left one for left reaches
    assert (independent_check(bent)["direction"] > 3.0).all()
    g = int(rec["gender"][0])
    v, _, f = _pose(GENDERS[g], rec["fullpose"][:1], rec["transl"][:1], rec["betas"][:1])
    com = _centroid(v[0], f)
    assert _inside_support(v[0], com)
    for shift in ([0.4, 0, 0], [0, 0, 0.4], [0, 0, -0.4]):  # a centre of mass off the feet fails
        assert not _inside_support(v[0], com + np.array(shift))


def test_mirrored_left_reaches_are_exact_mirrors(sample):
    _, splits = sample
    rec = _all(splits)
    right = np.nonzero(rec["grasp_type"] == 0)[0]
    left = np.array([np.nonzero((rec["reach_id"] == rec["reach_id"][i]) & (rec["grasp_type"] == 1))[0][0]
                     for i in right])
    for k in ("betas", "gender", "height", "target_height", "style"):
        np.testing.assert_array_equal(rec[k][right], rec[k][left])
    flip = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(rec["direction"][left], rec["direction"][right] * flip, atol=1e-7)
    perm = smplx_mirror_permutation()
    for g, name in enumerate(GENDERS):
        sel = rec["gender"][right] == g
        if not sel.any():
            continue
        r, lft = right[sel], left[sel]
        vr, jr, _ = _pose(name, rec["fullpose"][r], rec["transl"][r], rec["betas"][r])
        vl, jl, _ = _pose(name, rec["fullpose"][lft], rec["transl"][lft], rec["betas"][lft])
        template = np.load(STANDIN / "smplx" / f"SMPLX_{name.upper()}.npz")["v_template"]
        dist, mirror_vertex = cKDTree(template).query(template * flip)
        assert dist.max() < 1e-6  # the stand-in body is exactly symmetric
        np.testing.assert_allclose(vl[:, mirror_vertex], vr * flip, atol=2e-5)
        np.testing.assert_allclose(jl[:, perm], jr * flip, atol=2e-5)


def test_same_seed_same_output(tmp_path):
    cfg = rs.ReachSynthConfig(targets_per_batch=2, starts_per_target=2, keep_per_target=1, iterations=25)
    a = rs.generate(4, tmp_path / "a", seed=7, cfg=cfg, progress=False, max_batches=1)
    b = rs.generate(4, tmp_path / "b", seed=7, cfg=cfg, progress=False, max_batches=1)
    c = rs.generate(4, tmp_path / "c", seed=8, cfg=cfg, progress=False, max_batches=1)
    assert a["acceptance"] == b["acceptance"] and a["splits"] == b["splits"]
    for name in ("train", "val", "test"):
        ra, rb = rs.load_split(tmp_path / "a", name), rs.load_split(tmp_path / "b", name)
        for k in rs.RECORD_FIELDS:
            np.testing.assert_array_equal(ra[k], rb[k])
    # the raw solver output (before acceptance) is reproducible too, and depends on the seed
    def solve(seed):
        batch = rs.sample_batch(np.random.default_rng([seed, 0]), cfg)
        return [x.numpy() for x in rs.Solver(batch, cfg).solve(iterations=15)[:3]]

    sa, sb, sc = solve(7), solve(7), solve(8)
    for x, y, z in zip(sa, sb, sc, strict=True):
        np.testing.assert_array_equal(x, y)
        assert not np.array_equal(x, z)
    assert c["seed"] == 8


def test_joint_limits_are_mirror_symmetric():
    lo, hi = rs.joint_limits()
    for right, left in ((2, 1), (5, 4), (8, 7), (11, 10), (14, 13), (17, 16), (19, 18), (21, 20)):
        np.testing.assert_array_equal(lo[left], [lo[right][0], -hi[right][1], -hi[right][2]])
        np.testing.assert_array_equal(hi[left], [hi[right][0], -lo[right][1], -lo[right][2]])
    assert np.all(lo[1:] < hi[1:])


def test_directions_lie_in_the_reachable_band():
    rng = np.random.default_rng(0)
    h = rng.uniform(0.05, 2.0, 500)
    d = rs.sample_directions(rng, h)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    lo, hi = rs.elevation_band(h)
    elev = np.degrees(np.arcsin(d[:, 1]))
    assert np.all(elev >= lo - 1e-9) and np.all(elev <= hi + 1e-9)
    assert np.all(d[:, 2] < 0.2)  # the elbow sits back towards the body, which faces +z


def test_committed_dataset_matches_its_manifest():
    root = ROOT / "datasets" / "reaches"
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["count"] >= 50_000
    for info in manifest["splits"].values():
        n = 0
        for shard in info["shards"]:
            with np.load(root / shard["file"]) as data:
                k = len(data["grasp_type"])
                assert k == shard["records"]
                n += k
        assert n == info["count"] and info["right"] == info["left"] == n // 2
    assert sum(s["count"] for s in manifest["splits"].values()) == manifest["count"]
    assert (root / "preview.png").stat().st_size > 0

