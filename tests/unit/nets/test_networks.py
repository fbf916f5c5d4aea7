"""Network layouts against the research notes' state_dict tables, strict loading, and forward-pass shapes.

The official layouts are written out below as data, straight from the tables in
shared/research/cgrasp_grabnet_bps.md §1.2/§1.5 and creach_cwgrasp_flex.md §1.2, and turned into state_dicts
without touching the modules, so a layout drift in the modules fails here.
"""

from __future__ import annotations

import math

import pytest
import torch

from service.core import rotations
from service.core.bodies.palm import OFFICIAL_PALM_PAIR, palm_direction
from service.core.bundle import ModelBundle
from service.core.errors import ModelUnavailable
from service.core.nets.cgrasp import CGrasp, direction_condition, interaction_field, load_cgrasp
from service.core.nets.checkpoints import CheckpointError, load_strict, save_checkpoint
from service.core.nets.creach import CReach, decoder_input, encoder_input, load_creach, split_fullpose
from service.core.nets.refinenet import RefineNet, load_refinenet

# (prefix, kind, dims): bn C | rb Fin Fout | lin Fin Fout
CGRASP_TABLE = [
    ("enc_bn0", "bn", 4096), ("enc_bn1", "bn", 4393), ("enc_rb1", "rb", 4393, 512), ("enc_rb2", "rb", 4905, 512),
    ("enc_mu", "lin", 512, 16), ("enc_var", "lin", 512, 16), ("dec_bn1", "bn", 4099), ("dec_rb1", "rb", 4115, 512),
    ("dec_rb2", "rb", 4627, 512), ("dec_pose", "lin", 512, 96), ("dec_trans", "lin", 512, 3),
    ("dec_features", "lin", 512, 297),
]
REFINENET_TABLE = [
    ("bn1", "bn", 778), ("rb1", "rb", 877, 512), ("rb2", "rb", 1389, 512), ("rb3", "rb", 1389, 512),
    ("out_p", "lin", 512, 96), ("out_t", "lin", 512, 3),
]
CREACH_TABLE = [
    ("enc_bn1", "bn", 347), ("enc_rb1", "rb", 347, 256), ("enc_rb2", "rb", 603, 256), ("enc_rb3", "rb", 256, 256),
    ("enc_mu", "lin", 256, 8), ("enc_var", "lin", 256, 8), ("dec_bn1", "bn", 23), ("dec_rb1", "rb", 23, 256),
    ("dec_rb2", "rb", 279, 256), ("dec_rb3", "rb", 256, 256), ("dec_trans", "lin", 256, 3),
    ("dec_pose", "lin", 256, 330),
]
# Key and trainable-parameter counts stated in the notes.
EXPECTED = {"cgrasp": (89, 14_635_012), "refinenet": (57, 3_261_047), "creach": (None, 1_265_985)}
HIDDEN = 256  # ResBlock hidden width, always 256


def _shapes(table) -> list[tuple[str, tuple[int, ...], bool]]:
    """(key, shape, trainable) in checkpoint order."""
    out = []

    def bn(p, c):
        out.extend([(f"{p}.weight", (c,), True), (f"{p}.bias", (c,), True), (f"{p}.running_mean", (c,), False),
                    (f"{p}.running_var", (c,), False), (f"{p}.num_batches_tracked", (), False)])

    def lin(p, fin, fout):
        out.extend([(f"{p}.weight", (fout, fin), True), (f"{p}.bias", (fout,), True)])

    for prefix, kind, *dims in table:
        if kind == "bn":
            bn(prefix, dims[0])
        elif kind == "lin":
            lin(prefix, *dims)
        else:
            fin, fout = dims
            lin(f"{prefix}.fc1", fin, HIDDEN)
            bn(f"{prefix}.bn1", HIDDEN)
            lin(f"{prefix}.fc2", HIDDEN, fout)
            bn(f"{prefix}.bn2", fout)
            if fin != fout:
                lin(f"{prefix}.fc3", fin, fout)
    return out


def official_state_dict(table, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for key, shape, _ in _shapes(table):
        if key.endswith("num_batches_tracked"):
            sd[key] = torch.tensor(1234, dtype=torch.long)
        elif key.endswith("running_var"):
            sd[key] = torch.rand(shape, generator=g) + 0.5
        else:
            sd[key] = torch.randn(shape, generator=g) * 0.02
    return sd


CASES = [("cgrasp", CGrasp, CGRASP_TABLE), ("refinenet", RefineNet, REFINENET_TABLE), ("creach", CReach, CREACH_TABLE)]


@pytest.mark.parametrize(("name", "cls", "table"), CASES)
def test_table_counts_match_the_notes(name, cls, table):
    shapes = _shapes(table)
    n_keys, n_params = EXPECTED[name]
    if n_keys is not None:
        assert len(shapes) == n_keys
    assert sum(math.prod(s) for _, s, trainable in shapes if trainable) == n_params
    net = cls()
    assert sum(p.numel() for p in net.parameters() if p.requires_grad) == n_params


@pytest.mark.parametrize(("name", "cls", "table"), CASES)
def test_module_layout_is_the_official_one_key_for_key(name, cls, table):
    sd = cls().state_dict()
    assert [(k, tuple(v.shape)) for k, v in sd.items()] == [(k, s) for k, s, _ in _shapes(table)]


@pytest.mark.parametrize(("name", "cls", "table"), CASES)
def test_official_layout_loads_strictly(name, cls, table):
    sd = official_state_dict(table)
    net = cls()
    report = load_strict(net, sd)
    assert report.n_tensors == len(sd)
    for k, v in net.state_dict().items():
        assert torch.equal(v, sd[k]), k


@pytest.mark.parametrize(("name", "cls", "table"), CASES)
def test_missing_unexpected_and_mismatched_keys_fail_loudly(name, cls, table):
    sd = official_state_dict(table)
    first, last = next(iter(sd)), list(sd)[-1]
    missing = {k: v for k, v in sd.items() if k != last}
    with pytest.raises(CheckpointError) as err:
        load_strict(cls(), missing)
    assert err.value.missing == [last] and last in str(err.value)

    extra = dict(sd, **{"extra.weight": torch.zeros(2)})
    with pytest.raises(CheckpointError) as err:
        load_strict(cls(), extra)
    assert err.value.unexpected == ["extra.weight"]

    wrong = dict(sd)
    wrong[first] = torch.zeros(*sd[first].shape[:-1], sd[first].shape[-1] + 1)
    with pytest.raises(CheckpointError) as err:
        load_strict(cls(), wrong)
    assert err.value.mismatched[0][0] == first and "shape mismatch" in str(err.value)


def test_cgrasp_and_coarsenet_layouts_are_incompatible():
    coarse = official_state_dict([("enc_bn0", "bn", 4096), ("enc_bn1", "bn", 4108), ("enc_rb1", "rb", 4108, 512)])
    with pytest.raises(CheckpointError) as err:
        load_strict(CGrasp(), coarse)
    assert "enc_bn1.weight" in str(err.value) and err.value.missing


def test_files_load_with_weights_only_and_wrappers_are_explained(tmp_path):
    sd = official_state_dict(CREACH_TABLE)
    plain = tmp_path / "creach.pt"
    torch.save(sd, plain)
    net, report = load_creach(plain)
    assert not net.training and report.notes == []
    torch.save({"module." + k: v for k, v in sd.items()}, tmp_path / "dp.pt")
    _, report = load_creach(tmp_path / "dp.pt")
    assert any("module." in n for n in report.notes)
    torch.save({"state_dict": sd}, tmp_path / "wrapped.pt")
    _, report = load_creach(tmp_path / "wrapped.pt")
    assert any("state_dict" in n for n in report.notes)


class NotATensor:
    """A picklable custom class: weights_only loading must refuse it."""


def test_pickled_objects_are_refused(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"x": NotATensor()}, path)
    with pytest.raises(CheckpointError):
        load_creach(path)


def test_non_finite_checkpoint_is_refused():
    sd = official_state_dict(CREACH_TABLE)
    sd["dec_pose.bias"][0] = float("nan")
    with pytest.raises(CheckpointError, match="non-finite"):
        load_creach(sd)


def test_refinenet_drops_attached_mano_layer_keys_and_says_so():
    sd = official_state_dict(REFINENET_TABLE)
    sd["rhm_train.betas"] = torch.zeros(256, 10)
    sd["rhm_train.v_template"] = torch.zeros(778, 3)
    _net, report = load_refinenet(sd)
    assert report.ignored == ["rhm_train.betas", "rhm_train.v_template"]
    with pytest.raises(CheckpointError):  # only RefineNet's loader knows about the MANO layer
        load_strict(RefineNet(), sd)


def _identity_6d_bias(linear: torch.nn.Linear, n_joints: int, to_6d) -> None:
    with torch.no_grad():
        linear.weight.zero_()
        linear.bias.copy_(to_6d(torch.eye(3).expand(n_joints, 3, 3)).reshape(-1))


def test_cgrasp_encode_decode_shapes_and_conventions():
    torch.manual_seed(0)
    net = CGrasp().eval()
    b = 5
    bps, field, d = torch.rand(b, 4096) * 0.1, torch.randn(b, 99, 3) * 0.01, torch.randn(b, 3)
    q = net.encode(bps, field)
    assert q.mean.shape == (b, 16) and torch.all(q.scale > 0)
    out = net.decode(q.mean, bps, d)
    assert out["global_orient"].shape == (b, 3) and out["hand_pose"].shape == (b, 45)
    assert out["transl"].shape == (b, 3) and out["dist"].shape == (b, 297) and out["rotmats"].shape == (b, 16, 3, 3)
    # A pose head that outputs the identity's column-6D code must decode to a zero pose.
    _identity_6d_bias(net.dec_pose, 16, rotations.matrix_to_cgrasp_6d)
    out = net.decode(q.mean, bps, d)
    assert torch.allclose(out["global_orient"], torch.zeros(b, 3), atol=1e-6)
    assert torch.allclose(out["hand_pose"], torch.zeros(b, 45), atol=1e-6)
    # A rotated root decodes to that rotation (column convention).
    r = rotations.axis_angle_to_matrix(torch.tensor([0.3, -0.2, 0.5]))
    with torch.no_grad():
        net.dec_pose.bias[:6] = rotations.matrix_to_cgrasp_6d(r)
    out = net.decode(q.mean, bps, d)
    assert torch.allclose(out["global_orient"], torch.tensor([0.3, -0.2, 0.5]).expand(b, 3), atol=1e-5)


def test_cgrasp_concatenation_orders():
    torch.manual_seed(0)
    net = CGrasp().eval()
    seen = {}
    net.enc_rb2.register_forward_hook(lambda m, i, o: seen.__setitem__("enc", i[0]))
    net.dec_rb2.register_forward_hook(lambda m, i, o: seen.__setitem__("dec", i[0]))
    bps, field, d, z = torch.rand(3, 4096), torch.randn(3, 99, 3), torch.randn(3, 3), torch.randn(3, 16)
    net.encode(bps, field)
    x0 = net.enc_bn1(torch.cat([bps, field.reshape(3, -1)], 1))
    assert torch.allclose(seen["enc"][:, :4393], x0)  # [X0, H]
    net.decode(z, bps, d)
    assert torch.allclose(seen["dec"][:, :16], z)  # [z, BN(bps, dir)] first
    assert torch.allclose(seen["dec"][:, 16:4115], net.dec_bn1(torch.cat([bps, d], 1)))


def test_cgrasp_sampling_is_seeded_and_forward_trains():
    net = CGrasp()
    bps, d = torch.rand(4, 4096), torch.nn.functional.normalize(torch.randn(4, 3), dim=-1)
    a = net.sample(bps, d, generator=torch.Generator().manual_seed(7))
    b = net.sample(bps, d, generator=torch.Generator().manual_seed(7))
    c = net.sample(bps, d, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a["hand_pose"], b["hand_pose"]) and not torch.equal(a["hand_pose"], c["hand_pose"])
    assert net.training  # sample restores the mode
    out = net(bps, torch.randn(4, 99, 3) * 0.01, d)
    assert out["mean"].shape == out["std"].shape == (4, 16)
    out["transl"].sum().backward()
    assert net.dec_trans.weight.grad is not None


def test_cgrasp_decodes_the_same_from_an_objects_precomputed_terms():
    """The service computes the decoder's BPS products once per object: the same samples to float round-off, for
    trained statistics too (random batch-norm buffers and affine parameters)."""
    torch.manual_seed(0)
    net = CGrasp()
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            torch.nn.init.uniform_(m.weight, 0.5, 1.5)
            torch.nn.init.uniform_(m.bias, -0.2, 0.2)
    bps, d = torch.rand(4096), torch.nn.functional.normalize(torch.randn(6, 3), dim=-1)
    ref = net.sample(bps.expand(6, -1), d, generator=torch.Generator().manual_seed(3))
    got = net.sample(bps.expand(6, -1), d, generator=torch.Generator().manual_seed(3), terms=net.object_terms(bps))
    assert set(got) == set(ref)
    for k in ref:
        torch.testing.assert_close(got[k], ref[k], atol=1e-5, rtol=1e-5)
    assert net.training  # sample restores the mode


def _toy_hand_model(n_calls: list):
    base = torch.linspace(-0.05, 0.05, 778 * 3).reshape(778, 3)

    def hand(go, pose, transl):
        n_calls.append(go.shape[0])
        r = rotations.axis_angle_to_matrix(go)
        return base @ r.transpose(-1, -2) + transl[:, None] + 0.01 * pose.mean(-1)[:, None, None]

    return hand


def test_refinenet_iterates_with_the_hand_model_and_orders_h_before_x0():
    torch.manual_seed(0)
    net = RefineNet().eval()
    b = 3
    rot = rotations.random_rotation_matrices(16 * b, generator=torch.Generator().manual_seed(1)).float()
    go, fp = rot[:b], rot[b:].reshape(b, 15, 3, 3)
    transl, obj = torch.randn(b, 3) * 0.01, torch.randn(b, 2048, 3) * 0.05
    h2o = torch.rand(b, 778) * 0.02
    seen = []
    net.rb2.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    calls: list = []
    out = net(h2o_dist=h2o, fpose_rhand_rotmat_f=fp, trans_rhand_f=transl, global_orient_rhand_rotmat_f=go,
              verts_object=obj, hand_model=_toy_hand_model(calls))
    assert calls == [b, b]  # h2o recomputed before iterations 2 and 3
    assert out["global_orient"].shape == (b, 3) and out["hand_pose"].shape == (b, 45) and out["transl"].shape == (b, 3)
    pose6d = rotations.matrix_to_cgrasp_6d(torch.cat([go[:, None], fp], 1)).reshape(b, 96)
    x0 = torch.cat([net.bn1(h2o), pose6d, transl], 1)
    assert torch.allclose(seen[0][:, 512:], x0, atol=1e-6)  # [H, X0]
    with pytest.raises(ValueError, match="hand_model"):
        net(h2o, fp, transl, go, obj)
    one = net(h2o, fp, transl, go, obj, n_iters=1)
    assert one["transl"].shape == (b, 3)


def test_refinenet_with_zero_output_heads_returns_its_input():
    net = RefineNet().eval()
    with torch.no_grad():
        for lin in (net.out_p, net.out_t):
            lin.weight.zero_()
            lin.bias.zero_()
    aa = torch.tensor([[0.2, 0.1, -0.3]])
    go = rotations.axis_angle_to_matrix(aa)
    fp = torch.eye(3).expand(1, 15, 3, 3)
    out = net(torch.rand(1, 778), fp, torch.tensor([[0.01, 0.02, 0.03]]), go, torch.rand(1, 50, 3), n_iters=1)
    assert torch.allclose(out["global_orient"], aa, atol=1e-5)
    assert torch.allclose(out["hand_pose"], torch.zeros(1, 45), atol=1e-5)
    assert torch.allclose(out["transl"], torch.tensor([[0.01, 0.02, 0.03]]))


def test_creach_encode_decode_and_condition_order():
    torch.manual_seed(0)
    net = CReach().eval()
    b = 6
    rot = rotations.random_rotation_matrices(55 * b, generator=torch.Generator().manual_seed(2)).float()
    x = encoder_input(rot.reshape(b, 55, 3, 3), torch.randn(b, 3), torch.rand(b), torch.randn(b, 3), torch.randn(b, 10))
    assert x.shape == (b, 347)
    assert torch.allclose(x[:, :6], rotations.matrix_to_creach_6d(rot.reshape(b, 55, 3, 3)[:, 0]))  # rows first
    q = net.encode(x)
    assert q.mean.shape == (b, 8) and torch.all(q.scale > 0)
    h, d, be = torch.full((b,), 0.5), torch.tensor([[1.0, 2.0, 3.0]]).expand(b, 3), torch.arange(10.0).expand(b, 10)
    z, flag = torch.full((b, 8), -1.0), torch.ones(b)
    dec_x = decoder_input(h, d, be, z, flag)
    assert dec_x[0].tolist() == [0.5, 1.0, 2.0, 3.0, *range(10), *([-1.0] * 8), 1.0]
    out = net.decode(dec_x)
    assert out["pose"].shape == (b, 330) and out["trans"].shape == (b, 3) and out["rotmats"].shape == (b, 55, 3, 3)
    _identity_6d_bias(net.dec_pose, 55, rotations.matrix_to_creach_6d)
    r = rotations.axis_angle_to_matrix(torch.tensor([0.1, 0.4, -0.2]))
    with torch.no_grad():
        net.dec_pose.bias[:6] = rotations.matrix_to_creach_6d(r)
    params = split_fullpose(net.decode(dec_x)["rotmats"])
    assert {k: tuple(v.shape) for k, v in params.items()} == {
        "global_orient": (b, 3), "body_pose": (b, 63), "jaw_pose": (b, 3), "leye_pose": (b, 3), "reye_pose": (b, 3),
        "left_hand_pose": (b, 45), "right_hand_pose": (b, 45)}
    assert torch.allclose(params["global_orient"], torch.tensor([0.1, 0.4, -0.2]).expand(b, 3), atol=1e-5)
    assert torch.allclose(params["body_pose"], torch.zeros(b, 63), atol=1e-5)
    s1 = net.sample(h, d, be, flag, generator=torch.Generator().manual_seed(3))
    s2 = net.sample(h, d, be, flag, generator=torch.Generator().manual_seed(3))
    assert torch.equal(s1["trans"], s2["trans"])


def test_cgrasp_helpers():
    verts = torch.zeros(2, 778, 3)
    verts[:, 220] = torch.tensor([0.0, 0.0, 2.0])
    assert torch.allclose(palm_direction(verts, OFFICIAL_PALM_PAIR), torch.tensor([0.0, 0.0, 1.0]).expand(2, 3))
    obj = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]]).expand(2, 2, 3)
    verts[:, 1] = torch.tensor([0.9, 0.1, 0.0])
    f = interaction_field(verts, obj)
    assert f.shape == (2, 99, 3)
    assert torch.allclose(f[:, 0], torch.tensor([-0.1, 0.1, 0.0]).expand(2, 3), atol=1e-6)  # vertex 1 → (1,0,0)


def test_load_cgrasp_from_official_layout_file(tmp_path):
    path = tmp_path / "cgrasp.pt"
    torch.save(official_state_dict(CGRASP_TABLE), path)
    net, report = load_cgrasp(path)
    assert report.n_tensors == 89 and not net.training


def test_our_checkpoints_round_trip_in_the_official_format(tmp_path):
    torch.manual_seed(3)
    net = CReach()
    net(torch.randn(8, 347), {"wrist_height": torch.rand(8), "direction": torch.randn(8, 3),
                              "betas": torch.randn(8, 10), "grasp_type": torch.ones(8)})  # moves BN statistics
    sha = save_checkpoint(net, tmp_path / "ours.pt", half=False)
    raw = torch.load(tmp_path / "ours.pt", weights_only=True)
    assert list(raw) == [k for k, _, _ in _shapes(CREACH_TABLE)]  # plain state_dict, official key order
    loaded, report = load_creach(tmp_path / "ours.pt")
    assert len(sha) == 64 and report.notes == []
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)


def test_half_precision_checkpoints_load_into_float32_networks(tmp_path):
    torch.manual_seed(4)
    net = CReach()
    save_checkpoint(net, tmp_path / "half.pt")
    raw = torch.load(tmp_path / "half.pt", weights_only=True)
    assert all(v.dtype == torch.float16 for v in raw.values() if v.is_floating_point())
    loaded, _ = load_creach(tmp_path / "half.pt")
    for k, v in net.state_dict().items():
        got = loaded.state_dict()[k]
        assert got.dtype == v.dtype
        if v.is_floating_point():
            assert torch.allclose(got, v, rtol=1e-3, atol=1e-4), k
        else:
            assert torch.equal(got, v), k
    with pytest.raises(ModelUnavailable):
        ModelBundle(checkpoint_dir=tmp_path / "none").network("creach")


def test_direction_condition_negates_and_mirrors():
    a = torch.tensor([[0.0, 3.0, 4.0], [1.0, 0.0, 0.0]])
    assert torch.allclose(direction_condition(a), torch.tensor([[0.0, -0.6, -0.8], [-1.0, 0.0, 0.0]]))
    assert torch.allclose(direction_condition(a, "left"), torch.tensor([[0.0, -0.6, -0.8], [1.0, 0.0, 0.0]]))
    with pytest.raises(ValueError):
        direction_condition(a, "both")
