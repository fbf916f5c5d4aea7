"""``POST /v1/grasp`` through the real app, bundle and body models (random-weight networks: the plumbing)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from tests.helpers.clients import error, make_client, mesh_json
from tests.helpers.paths import ROOT


@pytest.fixture(scope="module")
def client(random_bundle):
    with make_client(bundle=random_bundle) as c:
        yield c


@pytest.fixture(scope="module")
def bottle() -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=0.035, height=0.16, sections=40)
    m.apply_translation([0.0, 0.0, 0.8 + 0.08])
    return m


@pytest.fixture(scope="module")
def table() -> trimesh.Trimesh:
    return trimesh.creation.box([1.2, 0.8, 0.05]).apply_translation([0.0, 0.0, 0.775])


def _body(obj, **extra) -> dict:
    return {"object": {"mesh": mesh_json(obj)}, **extra}


def test_given_direction_returns_grasps_with_mano_metrics_and_sdf(client, bottle):
    r = client.post("/v1/grasp", json=_body(bottle, approach_direction=[1.0, 0.0, 0.0], num_samples=3, seed=1))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["direction_source"] == "given"
    assert len(out["grasps"]) == 3
    g = out["grasps"][0]
    assert g["hand"] == "right" and g["mano"]["side"] == "right"
    assert len(g["mano"]["hand_pose"]) == 45 and len(g["mano"]["betas"]) == 10
    assert g["mano"]["body_model"] == "standin-mano-right"
    assert g["approach_direction"] == pytest.approx([1.0, 0.0, 0.0])
    assert np.linalg.norm(g["palm_direction"]) == pytest.approx(1.0, abs=1e-6)
    cos = -np.dot(g["palm_direction"], g["approach_direction"])
    assert g["direction_error_deg"] == pytest.approx(np.degrees(np.arccos(np.clip(cos, -1, 1))), abs=1e-3)
    assert set(g["metrics"]) == {"contact_ratio", "penetration_pct", "max_depth_mm", "penetration_depth_mm"}
    assert all(x["metrics"]["penetration_depth_mm"] is None for x in out["grasps"])  # opt-in: metrics_depth
    assert out["sdf"]["method"] == "ray_parity" and out["sdf"]["watertight"] is True
    assert out["models"]["network"] == "standin-cgrasp" and out["models"]["refinenet"] == "standin-refinenet"
    assert out["stats"]["seed"] == 1 and out["stats"]["polished"] is True
    assert out["timing_ms"]["total"] > 0


def test_mano_parameters_pose_the_hand_the_response_describes(client, bottle):
    r = client.post("/v1/grasp", json=_body(bottle, approach_direction=[0.0, -1.0, 0.2], hand="left", seed=3))
    g = r.json()["grasps"][0]
    assert g["mano"]["side"] == "left" and g["mano"]["body_model"] == "standin-mano-left"
    hand = client.app.state.bundle.bodies.get("standin-mano-left")
    p = {k: torch.tensor([g["mano"][k]], dtype=torch.float32) for k in ("global_orient", "hand_pose", "transl")}
    v = hand(**p).vertices[0].double().numpy()
    a, b = client.app.state.bundle.bodies.annotations("standin-mano-left")["mano"]["palm_direction_vertices"]
    d = (v[b] - v[a]) / np.linalg.norm(v[b] - v[a])
    np.testing.assert_allclose(d, g["palm_direction"], atol=1e-5)


def test_seed_makes_the_response_reproducible(client, bottle):
    body = _body(bottle, approach_direction=[0.0, 1.0, 0.0], num_samples=2, seed=11)
    a, b = client.post("/v1/grasp", json=body).json(), client.post("/v1/grasp", json=body).json()
    assert a["grasps"] == b["grasps"]


def test_without_a_direction_uniform_then_reaching_field(client, bottle, table):
    r = client.post("/v1/grasp", json=_body(bottle, num_samples=4, seed=2, polish=False))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["direction_source"] == "uniform"
    dirs = np.array([g["approach_direction"] for g in out["grasps"]])
    assert len(np.unique(dirs.round(6), axis=0)) == 4
    r = client.post("/v1/grasp", json=_body(bottle, receptacle={"mesh": mesh_json(table)}, num_samples=4, seed=2))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["direction_source"] == "reaching_field"
    dirs = np.array([g["approach_direction"] for g in out["grasps"]])
    assert (dirs[:, 2] > -0.2).all()  # the table blocks reaching from below


def test_baseline_network_and_no_refine_no_polish(client, bottle):
    r = client.post("/v1/grasp", json=_body(bottle, approach_direction=[1, 0, 0], network="cgrasp_baseline",
                                            refine=False, polish=False))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["models"]["network"] == "standin-cgrasp-baseline" and out["models"]["refinenet"] is None
    assert out["stats"]["refined"] is False and out["stats"]["polished"] is False


def test_open_mesh_is_served_and_says_winding_numbers(client, bottle):
    top = bottle.face_normals[:, 2] > 0.9
    open_mesh = trimesh.Trimesh(bottle.vertices, bottle.faces[~top], process=False)
    r = client.post("/v1/grasp", json=_body(open_mesh, approach_direction=[1, 0, 0]))
    assert r.status_code == 200, r.text
    assert r.json()["sdf"]["watertight"] is False and "winding" in r.json()["sdf"]["method"]


@pytest.mark.parametrize("extra, field", [
    ({"approach_direction": [0.0, 0.0, 0.0]}, "approach_direction"),
    ({"num_samples": 0}, "num_samples"),
    ({"network": "grabnet"}, "network"),
    ({"hand": "both"}, "hand"),
    ({"num_samples": 100000}, "num_samples"),
])
def test_bad_input_is_422_naming_the_field(client, bottle, extra, field):
    r = client.post("/v1/grasp", json=_body(bottle, **extra))
    assert r.status_code == 422, r.text
    assert field in str(r.json()["error"])


def test_degenerate_mesh_is_422(client):
    r = client.post("/v1/grasp", json={"object": {"mesh": {"vertices": [[0, 0, 0], [1, 0, 0], [2, 0, 0]],
                                                             "faces": [[0, 1, 2]]}}})
    assert "zero area" in error(r, 422, "degenerate_mesh", "object.mesh")["message"]


def test_missing_checkpoint_is_503(tmp_path, bottle):
    with make_client(checkpoint_dir=tmp_path) as c:
        r = c.post("/v1/grasp", json=_body(bottle, approach_direction=[1, 0, 0]))
    assert r.status_code == 503, r.text
    assert r.json()["error"]["code"] == "model_unavailable"


def test_unversioned_alias_serves_the_same(client, bottle):
    body = _body(bottle, approach_direction=[1, 0, 0], seed=5, polish=False)
    assert client.post("/grasp", json=body).json()["grasps"] == client.post("/v1/grasp", json=body).json()["grasps"]


def test_bundled_example_is_served(client):
    import json

    example = json.loads((ROOT / "openapi/examples/grasp_cup.json").read_text())
    r = client.post("/v1/grasp", json=example)
    assert r.status_code == 200, r.text
    assert len(r.json()["grasps"]) == example["num_samples"] and r.json()["direction_source"] == "given"


def test_metrics_depth_adds_the_penetration_depth_along_the_approach(client, bottle):
    body = _body(bottle, approach_direction=[1.0, 0.0, 0.0], num_samples=2, seed=1, polish=False)
    plain = client.post("/v1/grasp", json=body).json()["grasps"]
    deep = client.post("/v1/grasp", json={**body, "metrics_depth": True}).json()["grasps"]
    for p, d in zip(plain, deep, strict=True):
        m = d["metrics"]
        assert p["metrics"]["penetration_depth_mm"] is None
        assert isinstance(m["penetration_depth_mm"], float) and m["penetration_depth_mm"] >= 0.0
        assert (m["penetration_depth_mm"] > 0.0) == (m["max_depth_mm"] > 0.0)
        assert {k: v for k, v in p["metrics"].items() if k != "penetration_depth_mm"} == \
            {k: v for k, v in m.items() if k != "penetration_depth_mm"}
