"""Shipped body assets: checksums, the official-file path (chumpy MANO pickles), GET /v1/models, and the
reproducibility of ``grasp-service build-assets`` (needs the ``assets`` extra: anny)."""

from __future__ import annotations

import importlib.util
import json
import pickle
import shutil
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch

from service.core.bodies import assets as A
from service.core.bodies.models import ManoHand, SmplxBody
from service.core.bodies.registry import BodyModels
from service.core.bundle import ModelBundle
from service.core.checksums import cached_sha256_file as file_sha256

STANDIN = A.STANDIN_DIR
CARD = json.loads((STANDIN / "model_card.json").read_text())
HAS_ANNY = importlib.util.find_spec("anny") is not None


def test_committed_files_match_the_model_card():
    files = CARD["files"]
    expected = {"smplx/SMPLX_NEUTRAL.npz", "smplx/SMPLX_FEMALE.npz", "smplx/SMPLX_MALE.npz",
                "mano/MANO_RIGHT.pkl", "mano/MANO_LEFT.pkl", "annotations.json"}
    assert set(files) == expected
    for rel, digest in files.items():
        assert file_sha256(STANDIN / rel) == digest, f"{rel} differs from the model card"
    assert CARD["provenance"] == "standin" and "Apache-2.0" in json.dumps(CARD["licence"])
    assert "CC0" in json.dumps(CARD["licence"]) and CARD["command"].startswith("grasp-service build-assets")
    total = sum(p.stat().st_size for p in STANDIN.rglob("*") if p.is_file())
    assert total < 40 * 1024 * 1024


def test_npz_layout_is_the_official_one():
    with np.load(STANDIN / "smplx" / "SMPLX_NEUTRAL.npz") as z:
        v = z["v_template"].shape[0]
        assert z["shapedirs"].shape == (v, 3, 20)
        assert np.all(z["shapedirs"][:, :, 10:] == 0)  # zero expression directions
        assert z["posedirs"].shape == (v, 3, 486) and not np.any(z["posedirs"])
        assert z["J_regressor"].shape == (55, v) and np.allclose(z["J_regressor"].sum(1), 1.0, atol=1e-5)
        assert z["weights"].shape == (v, 55) and np.allclose(z["weights"].sum(1), 1.0, atol=1e-5)
        assert z["kintree_table"].shape == (2, 55)
        assert z["lmk_faces_idx"].shape == (51,) and z["lmk_bary_coords"].shape == (51, 3)
        assert z["dynamic_lmk_faces_idx"].shape == (79, 17)
        assert np.all(z["weights"][:, 22] == 0)  # the jaw moves nothing
    with open(STANDIN / "mano" / "MANO_RIGHT.pkl", "rb") as fh:
        mano = pickle.load(fh)
    assert all(isinstance(x, np.ndarray | str) for x in mano.values())  # plain numpy, no chumpy
    assert mano["J_regressor"].shape[0] == 16 and mano["kintree_table"].shape == (2, 16)


# ---------------------------------------------------------------------------------------------- official path


def _fake_chumpy_pickle(content: dict) -> bytes:
    """Pickle ``content`` with its arrays wrapped in objects of a class named chumpy.ch.Ch (as the licensed MANO
    files are), then forget the fake module again: the loader must cope without chumpy."""
    mod = types.ModuleType("chumpy")
    sub = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = x
            self._dirty_vars = set()

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    sub.Ch = Ch
    mod.ch = sub
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = mod, sub
    try:
        wrapped = {k: Ch(v) if k in ("shapedirs", "weights", "posedirs", "v_template") else v
                   for k, v in content.items()}
        wrapped["J_regressor"] = scipy.sparse.csc_matrix(content["J_regressor"])
        return pickle.dumps(wrapped, protocol=2)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


@pytest.fixture(scope="module")
def official_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("official")
    (root / "mano").mkdir()
    (root / "smplx").mkdir()
    for side in ("RIGHT", "LEFT"):
        with open(STANDIN / "mano" / f"MANO_{side}.pkl", "rb") as fh:
            content = pickle.load(fh)
        (root / "mano" / f"MANO_{side}.pkl").write_bytes(_fake_chumpy_pickle(content))
    shutil.copy(STANDIN / "smplx" / "SMPLX_NEUTRAL.npz", root / "smplx" / "SMPLX_NEUTRAL.npz")
    return root


def test_chumpy_mano_pickle_loads_without_chumpy(official_dir):
    assert importlib.util.find_spec("chumpy") is None or "chumpy" not in sys.modules
    with pytest.raises(ModuleNotFoundError):  # a plain unpickle would need chumpy
        pickle.loads((official_dir / "mano" / "MANO_RIGHT.pkl").read_bytes())
    data = A.read_mano_pkl(official_dir / "mano" / "MANO_RIGHT.pkl")
    assert isinstance(data["shapedirs"], np.ndarray) and data["shapedirs"].ndim == 3
    hand = ManoHand(A.find("official-mano-right", model_dir=official_dir))
    ref = ManoHand(A.find("standin-mano-right"))
    pose = 0.4 * torch.randn(2, 45, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(hand(hand_pose=pose).vertices, ref(hand_pose=pose).vertices, atol=1e-6)


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_plain_pickles_of_any_protocol(tmp_path, protocol):
    content = {"v_template": np.arange(6.0).reshape(2, 3), "f": np.array([[0, 1, 2]]), "bs_style": "lbs"}
    p = tmp_path / "MANO_RIGHT.pkl"
    p.write_bytes(pickle.dumps(content, protocol=protocol))
    out = A.read_mano_pkl(p)
    assert np.array_equal(out["v_template"], content["v_template"]) and out["bs_style"] == "lbs"


def test_unpickler_refuses_anything_else(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    p = tmp_path / "MANO_RIGHT.pkl"
    p.write_bytes(pickle.dumps({"f": Evil()}))
    with pytest.raises(pickle.UnpicklingError):
        A.read_mano_pkl(p)


def test_official_smplx_uses_the_library_defaults(official_dir):
    body = SmplxBody(A.find("official-smplx-neutral", model_dir=official_dir))
    assert body.asset.provenance == "official"
    # official files keep smplx's own extra-joint ids; the stand-in replaces them
    assert int(body.model.vertex_joint_selector.extra_joints_idxs[0]) == 9120
    standin = SmplxBody(A.find("standin-smplx-neutral"))
    assert int(standin.model.vertex_joint_selector.extra_joints_idxs[0]) != 9120


def test_models_endpoint_lists_body_assets(official_dir):
    from tests.helpers.clients import make_client

    bundle = ModelBundle.load(device="cpu", model_dir=official_dir)
    client = make_client(bundle=bundle, model_dir=official_dir)
    body = client.get("/v1/models").json()
    by_id = {m["id"]: m for m in body["models"]}
    for g in ("neutral", "female", "male"):
        m = by_id[f"standin-smplx-{g}"]
        assert m["provenance"] == "standin"
        assert m["sha256"][f"SMPLX_{g.upper()}.npz"] == CARD["files"][f"smplx/SMPLX_{g.upper()}.npz"]
    assert by_id["standin-mano-left"]["sha256"]["MANO_LEFT.pkl"] == CARD["files"]["mano/MANO_LEFT.pkl"]
    assert by_id["official-mano-right"]["provenance"] == "official"
    assert by_id["official-smplx-neutral"]["sha256"]["SMPLX_NEUTRAL.npz"] == file_sha256(
        official_dir / "smplx" / "SMPLX_NEUTRAL.npz")
    assert "official-smplx-female" not in by_id
    # the body models themselves are built on first use, once
    models = bundle.bodies
    assert isinstance(models, BodyModels) and models.get("standin-mano-right") is models.get("standin-mano-right")
    with pytest.raises(A.UnknownAsset):
        models.get("official-smplx-male")


# ---------------------------------------------------------------------------------------------- build-assets


def _arrays(root):
    out = {}
    for g in ("NEUTRAL", "FEMALE", "MALE"):
        with np.load(root / "smplx" / f"SMPLX_{g}.npz") as z:
            out.update({f"{g}/{k}": z[k] for k in z.files})
    for s in ("RIGHT", "LEFT"):
        with open(root / "mano" / f"MANO_{s}.pkl", "rb") as fh:
            out.update({f"MANO_{s}/{k}": v for k, v in pickle.load(fh).items() if isinstance(v, np.ndarray)})
    return out


def test_quads_split_along_the_shorter_diagonal_and_ties_the_same_way_on_every_machine():
    from service.assets.anny_source import split_quads

    # quad a=0 b=1 c=2 d=3 of a unit square: the diagonals tie; nudging a vertex by float round-off keeps a–c
    square = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    quad = np.array([[0, 1, 2, 3]])
    for nudge in (0.0, 1e-15, -1e-15):
        v = square.copy()
        v[2, 0] += nudge
        assert split_quads(v, quad).tolist() == [[0, 1, 2], [2, 3, 0]]
    # a clearly shorter b–d diagonal is taken, and both triangles keep the quad's winding
    kite = square.copy()
    kite[2] = [3.0, 3.0, 0.0]
    tris = split_quads(kite, quad)
    assert tris.tolist() == [[0, 1, 3], [3, 1, 2]]
    normals = np.cross(kite[tris[:, 1]] - kite[tris[:, 0]], kite[tris[:, 2]] - kite[tris[:, 0]])
    assert (normals[:, 2] > 0).all()


@pytest.mark.slow
@pytest.mark.skipif(not HAS_ANNY, reason="build-assets needs the assets extra (pip install -e '.[assets]': anny)")
def test_build_assets_is_reproducible(tmp_path):
    from click.testing import CliRunner

    from service.assets.standin import BuildConfig, build
    from service.cli import main

    # the command, twice, with a small sample: identical files
    for k in (1, 2):
        res = CliRunner().invoke(main, ["build-assets", "--out", str(tmp_path / f"small{k}"), "--samples", "40",
                                        "--no-previews"])
        assert res.exit_code == 0, res.output
    a, b = _arrays(tmp_path / "small1"), _arrays(tmp_path / "small2")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    card1 = json.loads((tmp_path / "small1" / "model_card.json").read_text())
    card2 = json.loads((tmp_path / "small2" / "model_card.json").read_text())
    assert card1["files"] == card2["files"]  # byte-identical files
    assert card1["command"].endswith("--samples 40")
    # the shipped settings reproduce the committed arrays: faces exactly (ties of a quad's diagonals split the
    # same way on every CPU), floats to a tolerance for other CPUs' round-off
    build(BuildConfig(out_dir=tmp_path / "full", previews=False), log=lambda *_: None)
    new, old = _arrays(tmp_path / "full"), _arrays(STANDIN)
    assert new.keys() == old.keys()
    for k in old:
        if k.endswith("lmk_faces_idx"):  # placeholder landmarks are farthest-point samples too (see below)
            assert new[k].shape == old[k].shape, k
            assert np.isin(new[k], old[k]).mean() >= 0.8, k
        elif np.issubdtype(old[k].dtype, np.integer):
            assert np.array_equal(new[k], old[k]), k
        else:
            assert np.allclose(new[k], old[k], atol=2e-5), k
    # annotations: the hand cut exactly; the sampled id sets (farthest-point samples can flip on a last-bit
    # difference of another CPU) almost exactly
    new_ann = json.loads((tmp_path / "full" / "annotations.json").read_text())
    old_ann = json.loads((STANDIN / "annotations.json").read_text())
    for key in ("right_hand_vertices", "left_hand_vertices", "gaze_vertices"):
        assert new_ann["smplx"][key] == old_ann["smplx"][key], key
    assert new_ann["mano"]["palm_direction_vertices"] == old_ann["mano"]["palm_direction_vertices"]
    for part, key in (("mano", "interaction_vertices"), ("smplx", "simplified_vertices"),
                      ("smplx", "feet_vertices")):
        a, b = set(new_ann[part][key]), set(old_ann[part][key])
        assert len(a & b) >= 0.95 * len(b), key
