"""``POST /v1/reaching-body`` through the real app and ModelBundle: bodies that reach, reproducibility, the error
model for every bad input, and 503 without a checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from tests.helpers.clients import error, make_client
from tests.helpers.paths import ROOT

REQUEST = {"target": [0.4, 0.1, 1.0], "approach_direction": [0.0, -0.9397, 0.3420], "hand": "right",
           "num_samples": 3, "seed": 7}


@pytest.fixture(scope="module")
def client(bundle):
    with make_client(bundle=bundle, max_samples=16) as c:
        yield c


def test_bodies_reach_the_target_along_the_direction(client):
    r = client.post("/v1/reaching-body", json=REQUEST)
    assert r.status_code == 200, r.text
    body = r.json()
    assert len(body["bodies"]) == 3 and body["seed"] == 7
    assert {m["id"] for m in body["models"]} == {"standin-creach", "standin-smplx-neutral"}
    assert body["timing_ms"]["total"] >= body["timing_ms"]["network"] > 0
    smplx_body = client.app.state.bundle.bodies.get("standin-smplx-neutral")
    requested = np.array(REQUEST["approach_direction"]) / np.linalg.norm(REQUEST["approach_direction"])
    for b in body["bodies"]:
        p = {k: torch.tensor([v]) for k, v in b["smplx"].items() if k not in ("gender", "body_model")}
        assert p["body_pose"].shape == (1, 63) and b["smplx"]["body_model"] == "standin-smplx-neutral"
        with torch.no_grad():
            out = smplx_body(**p)
        wrist = out.joints[0, 21].double().numpy()
        elbow = out.joints[0, 19].double().numpy()
        assert np.linalg.norm(wrist - REQUEST["target"]) == pytest.approx(b["wrist_error_m"], abs=1e-4)
        assert b["wrist_error_m"] < 0.03 and b["direction_error_deg"] < 5.0
        arm = (elbow - wrist) / np.linalg.norm(elbow - wrist)
        np.testing.assert_allclose(arm, b["arm_direction"], atol=1e-4)
        assert np.degrees(np.arccos(np.clip(arm @ requested, -1, 1))) == pytest.approx(b["direction_error_deg"],
                                                                                      abs=0.05)
        assert abs(float(out.vertices[0, :, 2].min())) < 1e-4 and b["lowest_vertex_z_m"] == 0.0
        # plausibility, against trimesh's mass properties and the joints posed here
        mesh = trimesh.Trimesh(out.vertices[0].double().numpy(), smplx_body.faces, process=False)
        plaus = b["plausibility"]
        np.testing.assert_allclose(plaus["centre_of_mass_m"], mesh.center_mass, atol=1e-4)
        neck = out.joints[0, 12].double().numpy() - out.joints[0, 0].double().numpy()
        assert plaus["trunk_lean_deg"] == pytest.approx(np.degrees(np.arccos(neck[2] / np.linalg.norm(neck))), abs=0.05)
        assert plaus["balance_margin_cm"] is not None and plaus["balanced"] == (plaus["balance_margin_cm"] >= 0)
        assert plaus["left_leg_supported"] or plaus["right_leg_supported"]  # the lowest vertex is on the floor
        assert plaus["head_in_receptacle_share"] is None


def test_same_seed_same_bodies_left_hand_and_alias(client):
    req = {**REQUEST, "hand": "left", "approach_direction": [0.0, 0.9397, 0.3420], "gender": "male",
           "num_samples": 2}
    a = client.post("/v1/reaching-body", json=req).json()
    b = client.post("/reaching-body", json=req).json()
    assert a["bodies"] == b["bodies"]
    assert a["bodies"][0]["smplx"]["gender"] == "male"
    assert all(x["wrist_error_m"] < 0.03 for x in a["bodies"])
    raw = client.post("/v1/reaching-body", json={**req, "correct": False}).json()
    assert raw["bodies"] != a["bodies"]
    assert np.mean([x["wrist_error_m"] for x in raw["bodies"]]) > np.mean([x["wrist_error_m"] for x in a["bodies"]])


@pytest.mark.parametrize(("change", "status", "code", "field"), [
    ({"approach_direction": [0.0, -2.0, 0.5]}, 422, "invalid_input", "approach_direction"),
    ({"approach_direction": [0.0, 0.0, 0.0]}, 422, "invalid_input", "approach_direction"),
    ({"approach_direction": [0.0, 0.0, 1.0]}, 422, "vertical_approach", "approach_direction"),
    ({"target": [0.0, 0.0, 2.4]}, 422, "out_of_reach", "target"),
    ({"target": [0.0, 0.0, 0.01]}, 422, "out_of_reach", "target"),
    ({"num_samples": 17}, 422, "too_many_samples", "num_samples"),
    ({"num_samples": 0}, 422, "invalid_request", "num_samples"),
    ({"betas": [0.0] * 3}, 422, "invalid_request", "betas"),
    ({"hand": "both"}, 422, "invalid_request", "hand"),
    ({"gender": "robot"}, 422, "invalid_request", "gender"),
    ({"target": [0.0, 1.0]}, 422, "invalid_request", "target"),
    ({"colour": "red"}, 422, "invalid_request", "colour"),
])
def test_bad_input_names_its_field(client, change, status, code, field):
    error(client.post("/v1/reaching-body", json={**REQUEST, **change}), status, code, field)


def test_without_a_checkpoint_it_is_503(tmp_path):
    with make_client(checkpoint_dir=tmp_path, data_dir=tmp_path) as c:  # no creach.pt here
        error(c.post("/v1/reaching-body", json=REQUEST), 503, "model_unavailable")


def test_the_bundled_example_request_works(client):
    import json

    example = json.loads((ROOT / "openapi/examples/reaching_body.json").read_text())
    body = client.post("/v1/reaching-body", json=example).json()
    assert len(body["bodies"]) == example["num_samples"]
    assert all(b["wrist_error_m"] < 0.03 for b in body["bodies"])
