"""``avatar.glb`` and ``scene.glb?rigged=true`` of real whole-body jobs (the demo scene, right hand, and a left-hand
job) from a real server: the Khronos validator finds no error, the file re-skins (standard glTF formula, from the
file alone) to the smplx library's vertices of the returned parameters, and the clip's last frame is the grasp."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import smplx
import torch

from service.client import GraspClient
from service.core.avatar.gltf import Z_UP_TO_Y_UP
from tests.e2e.conftest import needs_checkpoints
from tests.helpers.gltf_skin import GlbFile
from tests.helpers.paths import ROOT
from tests.helpers.tools import validate_gltf

pytestmark = [pytest.mark.e2e, needs_checkpoints]
EXAMPLE = json.loads((ROOT / "openapi/examples/wholebody_shelf.json").read_text())  # the demo scene
SMPLX_KEYS = ("betas", "global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose",
              "reye_pose", "expression", "transl")


def smplx_vertices(params: dict) -> np.ndarray:
    """The returned parameters posed by the smplx library on the shipped body files, in glTF's y-up frame."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = smplx.create(str(ROOT / "models/bodies/standin"), model_type="smplx", gender=params["gender"],
                             num_betas=10, ext="npz", use_pca=False, flat_hand_mean=True, num_expression_coeffs=10)
    with torch.no_grad():
        out = model(**{k: torch.tensor([params[k]], dtype=torch.float32) for k in SMPLX_KEYS})
    return out.vertices[0].double().numpy() @ Z_UP_TO_Y_UP.T


@pytest.fixture(scope="module", params=["right", "left"])
def job(request, served):
    with GraspClient(served.base_url, timeout=120) as client:
        body = {**EXAMPLE, "hand": request.param, "seed": 11, "optimization": {"profile": "fast",
                                                                                 "max_iterations": 60}}
        done = client.wait(client.submit(body).job_id, timeout_s=300)
        files = {k: client.avatar_glb(done.job_id, influences=k) for k in (8, 4)}
        rigged = client.scene_glb(done.job_id, rigged=True, influences=4)
        headers = client.request("GET", f"/v1/jobs/{done.job_id}/avatar.glb", params={"influences": 4}).headers
        assert headers["x-skinning-influences"] == "4" and headers["content-type"] == "model/gltf-binary"
        return {"hand": request.param, "job": done, "files": files, "rigged": rigged, "headers": headers,
                "reference": smplx_vertices(done.result.samples[0].smplx.model_dump())}


def test_every_file_passes_the_khronos_validator(job, tmp_path):
    paths = []
    for name, data in [("avatar8", job["files"][8]), ("avatar4", job["files"][4]), ("rigged", job["rigged"])]:
        paths.append(tmp_path / f"{job['hand']}_{name}.glb")
        paths[-1].write_bytes(data)
    for report in validate_gltf(*paths):
        assert report["errors"] == 0, report["messages"]


def test_the_avatar_reskins_to_the_returned_body_and_its_clip_ends_in_the_grasp(job):
    ref = job["reference"]
    f8, f4 = GlbFile(job["files"][8]), GlbFile(job["files"][4])
    assert np.linalg.norm(f8.skinned_positions("body") - ref, axis=1).max() <= 1e-3
    end, _ = f8.animated_trs(0, 1e9)
    assert np.linalg.norm(f8.skinned_positions("body", end) - ref, axis=1).max() <= 1e-3  # last frame = grasp
    err4 = np.linalg.norm(f4.skinned_positions("body") - ref, axis=1)
    assert err4.mean() <= 1e-4
    assert float(job["headers"]["x-skinning-error-mean-mm"]) == pytest.approx(1000 * err4.mean(), abs=0.01)
    start, _ = f8.animated_trs(0, 0.0)
    assert np.linalg.norm(f8.skinned_positions("body", start) - ref, axis=1).max() > 0.1  # it does move


def test_the_avatar_sits_in_the_scene_frame_beside_the_object(job):
    f = GlbFile(job["files"][8])
    names = {n.name for n in f.gltf.nodes}
    assert {"world", "pelvis", "body", "object", "receptacle"} <= names and "guide_hand" not in names
    rigged = GlbFile(job["rigged"])
    assert {"body", "guide_hand", "object", "receptacle"} <= {n.name for n in rigged.gltf.nodes}
    obj = f.static_positions("object")
    hand = job["reference"][np.linalg.norm(job["reference"] - obj.mean(0), axis=1) < 0.15]
    assert len(hand) > 50  # the grasping hand is at the object, in the same (y-up) frame
