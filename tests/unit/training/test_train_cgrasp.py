"""CGrasp / RefineNet training (service/training/train/: cgrasp, refinenet, grasp_tensors): the
training tensors match the data, tiny runs on the committed sample reduce their losses, the saved float16
checkpoints reload strictly, and a trained CGrasp actually follows its direction condition."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from service.core.nets.bps import encode, load_basis
from service.core.nets.cgrasp import load_cgrasp
from service.core.nets.refinenet import load_refinenet
from service.training.synth.grasps import load_grasps
from service.training.train.cgrasp import CGraspTrainConfig, CGraspTrainer, hand_and_annotations, train_cgrasp
from service.training.train.grasp_tensors import HandLayer, build_grasp_tensors, nearest_indices
from service.training.train.refinenet import RefineNetTrainConfig, train_refinenet
from tests.helpers.paths import DATA

SAMPLE = DATA / "grasps_sample"
SPLIT = "val"  # the sample's only split: tiny runs train and validate on it


@pytest.fixture(scope="module", autouse=True)
def _cache(tmp_path_factory):
    """The training tensors' cache in the session's temporary folder, not the user's (restored after)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GRASP_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "cache"))
        yield


@pytest.fixture(scope="module")
def hand():
    h, ann = hand_and_annotations()
    return h, HandLayer(h), ann


@pytest.fixture(scope="module")
def tensors(hand):
    _, layer, ann = hand
    return build_grasp_tensors(SAMPLE, SPLIT, layer, ann, n_rotations=6, seed=3)


def test_hand_layer_matches_the_smplx_mano_forward(hand):
    h, layer, _ = hand
    g, _ = load_grasps(SAMPLE, SPLIT)
    t = {k: torch.as_tensor(g[k][:5]) for k in ("global_orient", "hand_pose", "transl")}
    ref = h(**t).vertices
    ours = layer.from_axis_angle(t["global_orient"].float(), t["hand_pose"].float(), t["transl"].float())
    assert ours.shape == (5, 1629, 3)
    assert (ours - ref).abs().max() < 1e-5


def test_nearest_indices_are_exact():
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(3, 200, 3, generator=gen), torch.randn(3, 300, 3, generator=gen)
    ia, ib = nearest_indices(a, b)
    d = torch.cdist(a, b)
    assert torch.equal(ia, d.argmin(-1)) and torch.equal(ib, d.argmin(1))


def test_training_tensors_follow_the_data_under_rotation(tensors, hand):
    _, layer, ann = hand
    g, _ = load_grasps(SAMPLE, SPLIT)
    # canonical palm direction = the data's (world-frame) palm direction turned back by the object's pose
    r = torch.as_tensor(g["object_rotation"]).float()
    back = (torch.as_tensor(g["palm_direction"]).float()[:, None] @ r)[:, 0]
    assert (back - tensors.palm).abs().max() < 1e-4
    # a rotated sample: MANO parameters, vertices, direction and BPS all turned by the same S_k
    idx, k = torch.arange(6), torch.arange(6) % tensors.n_rotations
    b = tensors.batch(idx, k, layer.j0)
    assert (layer(b["rotmats"], b["transl"]) - b["verts"]).abs().max() < 1e-5
    i, j = ann["mano"]["palm_direction_vertices"]
    d = b["verts"][:, j] - b["verts"][:, i]
    assert (d / d.norm(dim=-1, keepdim=True) - b["palm"]).abs().max() < 1e-4
    basis = load_basis()
    for n in (1, 4):
        assert np.allclose(encode(b["points"][n].double().numpy(), basis), b["bps"][n].numpy(), atol=1e-5)
    assert not torch.allclose(b["bps"][1], tensors.bps[tensors.obj[1], 0])  # the rotation changed the code
    # distances are rotation-invariant: h2o of the rotated hand against the rotated points is the cached one
    ih, _ = nearest_indices(b["verts"], b["points"])
    h2o = (b["verts"] - torch.gather(b["points"], 1, ih[..., None].expand(-1, -1, 3))).norm(dim=-1)
    assert (h2o - b["h2o"]).abs().max() < 1e-5


@pytest.mark.slow
def test_tiny_cgrasp_run_reduces_the_loss_and_reloads_strictly(tmp_path):
    cfg = CGraspTrainConfig(data_dir=str(SAMPLE), epochs=5, time_limit_min=None, batch_size=14, n_rotations=4,
                            val_rotations=1, kl_warmup_epochs=1)
    res = train_cgrasp(cfg, tmp_path / "cgrasp.pt", train_split=SPLIT, val_split=SPLIT, show_progress=False)
    first, best = res.history[0]["val_total"], min(h["val_total"] for h in res.history)
    assert best < 0.8 * first
    assert res.history[-1]["train_total"] < res.history[0]["train_total"]
    _net, report = load_cgrasp(tmp_path / "cgrasp.pt")
    assert report.n_tensors == 89
    state = torch.load(tmp_path / "cgrasp.pt", weights_only=True)
    assert state["dec_rb1.fc1.weight"].dtype == torch.float16
    card = json.loads((tmp_path / "cgrasp.json").read_text())
    assert card["best_epoch"] == res.best_epoch and card["sha256"] and card["seed"] == cfg.seed
    assert card["data"]["train"]["manifest_sha256"] and card["licence"].startswith("Apache-2.0")


def test_the_validation_split_may_come_from_another_set(tmp_path):
    """A set made in shards has only a train split: ``val_data_dir`` takes the validation split from elsewhere."""
    import shutil

    shards = tmp_path / "sharded"
    shards.mkdir()
    shutil.copy(SAMPLE / "grasps_val_000.npz", shards / "grasps_train_000.npz")
    manifest = json.loads((SAMPLE / "manifest_val.json").read_text())
    manifest["split"] = "train"
    manifest["shards"][0]["path"] = "grasps_train_000.npz"
    (shards / "manifest_train.json").write_text(json.dumps(manifest))
    cfg = CGraspTrainConfig(data_dir=str(shards), val_data_dir=str(SAMPLE), epochs=1, time_limit_min=None,
                            batch_size=14, n_rotations=4, val_rotations=1, kl_warmup_epochs=1)
    with pytest.raises(FileNotFoundError):
        train_cgrasp(CGraspTrainConfig(data_dir=str(shards), epochs=1, n_rotations=4), tmp_path / "none.pt",
                     show_progress=False)
    res = train_cgrasp(cfg, tmp_path / "cgrasp.pt", show_progress=False)
    card = json.loads((tmp_path / "cgrasp.json").read_text())
    assert card["data"]["dir"] == str(shards) and card["data"]["val"]["dir"] == str(SAMPLE)
    val_sha = hashlib.sha256((SAMPLE / "manifest_val.json").read_bytes()).hexdigest()
    assert card["data"]["val"]["manifest_sha256"] == val_sha
    assert card["data"]["train"]["manifest_sha256"] != val_sha and res.epochs_run == 1


@pytest.mark.slow
def test_tiny_refinenet_run_reduces_the_loss_and_reloads_strictly(tmp_path):
    cfg = RefineNetTrainConfig(data_dir=str(SAMPLE), epochs=4, time_limit_min=None, batch_size=10, n_rotations=4,
                               val_rotations=1)
    res = train_refinenet(cfg, tmp_path / "refinenet.pt", train_split=SPLIT, val_split=SPLIT, show_progress=False)
    assert min(h["train_total"] for h in res.history[-2:]) < 0.8 * res.history[0]["train_total"]
    net, report = load_refinenet(tmp_path / "refinenet.pt")
    assert net.n_hand_verts == 1629 and report.n_tensors == 57
    card = json.loads((tmp_path / "refinenet.json").read_text())
    assert card["sha256"] and card["best_epoch"] == res.best_epoch
    # the reloaded file gives the figures the card reports (float16 storage, float32 network)
    assert card["validation_at_best_epoch_reloaded"]["val_total"] == pytest.approx(res.best_val["val_total"], 1e-3)


@pytest.mark.slow
def test_a_short_overfit_run_follows_the_requested_direction(tensors, hand):
    """Trained on the sample, the decoder's palm direction (prior samples) follows the condition far better than
    chance (90° for unrelated directions), and turning the condition turns the decoded hand with it."""
    _, layer, ann = hand
    cfg = CGraspTrainConfig(data_dir=str(SAMPLE), n_rotations=6, batch_size=29, seed=3)
    tr = CGraspTrainer(cfg, tensors, tensors, layer, ann)
    for _ in range(50):
        tr.step(torch.randperm(len(tensors), generator=tr.gen), 1.0)
    net = tr.net.eval()
    idx = torch.arange(len(tensors))
    b = tensors.batch(idx, torch.zeros_like(idx), layer.j0)

    def decoded(cond):
        out = net.sample(b["bps"], cond, generator=torch.Generator().manual_seed(0))
        v = layer(out["rotmats"], out["transl"])
        d = v[:, ann["mano"]["palm_direction_vertices"][1]] - v[:, ann["mano"]["palm_direction_vertices"][0]]
        return d / d.norm(dim=-1, keepdim=True)

    def angle(a, c):
        return torch.rad2deg(torch.arccos((a * c).sum(-1).clamp(-1, 1)))

    own = angle(decoded(b["palm"]), b["palm"])
    assert own.mean() < 60
    # a different object's direction: the hand follows the new condition, not the old one
    other = b["palm"].roll(7, 0)
    got = decoded(other)
    assert angle(got, other).mean() < angle(got, b["palm"]).mean()
