"""CReach training on the committed sample set: subset skinning is exact, the loss falls, the checkpoint reloads
strictly, and the model card carries the measured figures of the reloaded file."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from service.core import rotations
from service.core.bodies.kinematics import SubsetSkinner
from service.core.bodies.registry import BodyModels
from service.core.checksums import sha256_file
from service.core.nets import creach
from service.training.train.creach import CReachTrainConfig, load_tensors, make_skinner, prior_scores, train, write_card
from tests.helpers.paths import DATA

SAMPLE = DATA / "reaches_sample"


@pytest.fixture(scope="module")
def bodies():
    return BodyModels()


def test_subset_skinner_matches_smplx(bodies):
    """Joints and vertices of mixed-gender batches equal the smplx library's posed body."""
    models = [bodies.get(f"standin-smplx-{g}") for g in ("female", "male")]
    ids = np.arange(0, models[0].model.v_template.shape[0], 37)
    skin = SubsetSkinner([m.model for m in models], ids)
    g = torch.Generator().manual_seed(1)
    aa = torch.randn(6, 55, 3, generator=g) * 0.4
    betas = torch.randn(6, 10, generator=g)
    transl = torch.randn(6, 3, generator=g)
    gender = torch.tensor([0, 1, 1, 0, 1, 0])
    joints, verts = skin(rotations.axis_angle_to_matrix(aa), betas, gender, transl)
    for gi, body in enumerate(models):
        sel = gender == gi
        fp = aa[sel].reshape(-1, 165)
        out = body(betas=betas[sel], global_orient=fp[:, :3], body_pose=fp[:, 3:66], jaw_pose=fp[:, 66:69],
                   leye_pose=fp[:, 69:72], reye_pose=fp[:, 72:75], left_hand_pose=fp[:, 75:120],
                   right_hand_pose=fp[:, 120:], transl=transl[sel])
        torch.testing.assert_close(joints[sel], out.joints[:, :55], atol=1e-5, rtol=0)
        torch.testing.assert_close(verts[sel], out.vertices[:, ids], atol=1e-5, rtol=0)



def test_both_chain_strategies_agree(bodies):
    """Pointer doubling (small batches) and level-by-level chaining (large ones) give the same joints and
    rotations, with gradients: the batch size picks the strategy, never the result."""
    tree = SubsetSkinner([bodies.get("standin-smplx-neutral").model], np.arange(10)).tree
    n = tree.doubling_max_batch + 4
    g = torch.Generator().manual_seed(2)
    rot = rotations.axis_angle_to_matrix(torch.randn(n, 55, 3, generator=g) * 0.5).requires_grad_()
    rest = torch.randn(n, 55, 3, generator=g)
    big_r, big_p = tree.chain(rot, rest)  # level by level
    small = [tree.chain(rot[i:i + 4], rest[i:i + 4]) for i in range(0, n, 4)]  # pointer doubling
    torch.testing.assert_close(big_r, torch.cat([s[0] for s in small]), atol=1e-5, rtol=0)
    torch.testing.assert_close(big_p, torch.cat([s[1] for s in small]), atol=1e-5, rtol=0)
    (grad_big,) = torch.autograd.grad(big_p.square().sum(), rot)
    (grad_small,) = torch.autograd.grad(sum(s[1].square().sum() for s in small), rot)
    torch.testing.assert_close(grad_big, grad_small, atol=1e-4, rtol=1e-4)

def test_dataset_tensors_reproduce_the_stored_reach(bodies):
    """Posing the stored records gives the stored wrist and arm direction: the loss targets are consistent."""
    data = load_tensors(SAMPLE, "train")
    skin, _ = make_skinner(bodies)
    joints, _ = skin(data.rotmats, data.betas, data.gender, data.transl, vertices=False)
    right = data.grasp_type < 0.5
    wrist = torch.where(right[:, None], joints[:, 21], joints[:, 20])
    torch.testing.assert_close(wrist, data.wrist, atol=2e-4, rtol=0)
    torch.testing.assert_close(data.transl_rel, data.transl - data.wrist, atol=1e-5, rtol=0)


@pytest.mark.slow
def test_tiny_training_run_reduces_the_loss_and_writes_a_card(tmp_path, bodies):
    out = tmp_path / "creach.pt"
    cfg = CReachTrainConfig(batch_size=30, max_epochs=6, patience=50, seed=1)
    logs: list[str] = []
    result = train(SAMPLE, out, cfg, bodies=bodies, log=logs.append)
    losses = [r["train"]["total"] for r in result.history]
    assert len(losses) == 6 and losses[-1] < 0.8 * losses[0]
    assert 1 <= result.best_epoch <= 6 and out.is_file()
    net, report = creach.load_creach(out)  # strict: every key and shape of the released layout
    assert report.n_tensors == len(creach.CReach().state_dict())
    assert all(v.dtype == torch.float16 for v in torch.load(out, weights_only=True).values()
               if v.is_floating_point())
    card = write_card(out, result, cfg, SAMPLE, "grasp-service train creach (test)", bodies=bodies)
    on_disk = json.loads(out.with_suffix(".json").read_text())
    assert on_disk["sha256"] == sha256_file(out) == card["sha256"]
    assert on_disk["training"]["best_epoch"] == result.best_epoch
    figures = on_disk["figures"]["validation_prior_network_only"]
    skin, _ = make_skinner(bodies)
    again = prior_scores(net, skin, load_tensors(SAMPLE, "val"), seed=cfg.val_seed)
    assert figures["direction_deg"] == pytest.approx(again["direction_deg"], abs=1e-3)
    assert figures["wrist_cm"] == pytest.approx(again["wrist_cm"], abs=1e-3)


def test_identity_init_starts_every_joint_near_the_rest_pose():
    """Default initialisation decodes random rotations (mean ~128°); the identity start is within a few degrees
    of the rest pose and at the given mean translation, with the released layout untouched."""
    from service.training.train.creach import init_near_identity

    torch.manual_seed(0)
    net = creach.CReach()
    keys = {k: v.shape for k, v in net.state_dict().items()}
    init_near_identity(net, torch.tensor([0.1, -0.9, 0.2]))
    assert {k: v.shape for k, v in net.state_dict().items()} == keys
    g = torch.Generator().manual_seed(0)
    out = net.sample(torch.rand(32, generator=g) * 2, torch.nn.functional.normalize(torch.randn(32, 3, generator=g)),
                     torch.randn(32, 10, generator=g), (torch.rand(32, generator=g) > 0.5).float(), generator=g)
    angle = torch.rad2deg(rotations.geodesic_angle(out["rotmats"], torch.eye(3).expand(32, 55, 3, 3)))
    assert angle.max() < 15.0
    torch.testing.assert_close(out["trans"].mean(0), torch.tensor([0.1, -0.9, 0.2]), atol=0.25, rtol=0)


def test_standing_records_keep_what_the_limits_allow(bodies):
    """The training filter: lean and balance margin as the smplx body posed from each record measures them."""
    from service.training.synth.reaches import trunk_lean_deg
    from service.training.train.creach import standing_records

    data = load_tensors(SAMPLE, "train")
    skin, _ = make_skinner(bodies)
    assert standing_records(data, skin, CReachTrainConfig()) is data  # no limits: every record
    fem = bodies.get("standin-smplx-female")
    male = bodies.get("standin-smplx-male")
    lean = []
    for i in range(len(data)):  # the oracle: the smplx library's joints of each record
        body = fem if int(data.gender[i]) == 0 else male
        aa = rotations.matrix_to_axis_angle(data.rotmats[i].double()).float().reshape(1, -1)
        with torch.no_grad():
            j = body(global_orient=aa[:, :3], body_pose=aa[:, 3:66], betas=data.betas[i:i + 1]).joints[:, :55]
        lean.append(float(trunk_lean_deg(j.double().numpy())[0]))
    lean = np.array(lean)
    gaps = np.diff(np.sort(lean))
    i = len(lean) // 2 + int(np.argmax(gaps[len(lean) // 2:] > 0.01))  # a limit well away from any record's lean
    limit = float(np.sort(lean)[i] + gaps[i] / 2)
    kept = standing_records(data, skin, CReachTrainConfig(max_lean_deg=limit, min_com_margin_m=0.01))
    margin = data.com_margin.numpy()
    assert np.abs(margin - 0.01).min() > 1e-6
    expect = (lean <= limit) & (margin >= 0.01)
    assert 0 < len(kept) == int(expect.sum()) < len(data)
    np.testing.assert_allclose(kept.height.numpy(), data.height.numpy()[expect])
