"""Stage 1's standing terms (balance, legs, lean, head) on constructed bodies, and an optimisation that
brings a falling body back over its feet while its hand stays on the guide."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from service.core.plausibility import plausibility, regions_of
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from service.core.wholebody.balance import StandingTerms
from service.core.wholebody.optimise import OptimisationInput, optimise
from service.core.wholebody.poser import Poser
from service.core.wholebody.profiles import PROFILES
from service.core.wholebody.scene_data import convex_hull
from tests.unit.wholebody.test_wholebody import BODY, guide_from_pose, sets_for, standing


def tipped(bundle, degrees: float) -> dict[str, np.ndarray]:
    """The standing rest body tipped forward (towards −y, where it faces) about its toe tips, feet on the floor."""
    body = bundle.bodies.get(BODY)
    p = standing(bundle)

    def posed(params: dict):
        with torch.no_grad():
            return body(**{k: torch.as_tensor(x, dtype=torch.float32) for k, x in params.items()})

    out = posed(p)
    v, root = out.vertices[0].double().numpy(), out.joints[0, 0].double().numpy()
    toe = v[v[:, 1].argmin()]
    r = axis_angle_to_matrix(torch.tensor([np.radians(-degrees), 0.0, 0.0], dtype=torch.float64)).numpy()
    orient = r @ axis_angle_to_matrix(torch.as_tensor(p["global_orient"][0], dtype=torch.float64)).numpy()
    p["global_orient"] = matrix_to_axis_angle(torch.as_tensor(orient)).numpy()[None]
    p["transl"] = p["transl"] + ((root - toe) @ r.T + toe - root)[None]  # the root turned about the toe too
    p["transl"][:, 2] -= float(posed(p).vertices[..., 2].min())
    return p


def _terms(bundle, params: dict, object_height: float, planes=None) -> dict[str, float]:
    body = bundle.bodies.get(BODY)
    sets = sets_for(bundle, "right")
    poser = Poser(body, sets, np.zeros((1, 10)), np.zeros((1, 10)), subset=True)
    out = poser({k: torch.as_tensor(v, dtype=body.dtype) for k, v in params.items()})
    terms = StandingTerms(sets, torch.tensor([object_height]), planes, body.dtype)(out)
    return {k: float(v[0]) for k, v in terms.items()}


def test_standing_terms_on_constructed_bodies(bundle):
    upright = _terms(bundle, standing(bundle), 0.9)
    assert upright["balance"] == 0.0 and upright["legs"] == 0.0 and upright["lean"] == 0.0
    falling = _terms(bundle, tipped(bundle, 20.0), 0.9)
    assert falling["balance"] > 0.0  # the centre of mass past the toes
    bowed = tipped(bundle, 45.0)
    assert _terms(bundle, bowed, 0.9)["lean"] > 0.0 and _terms(bundle, bowed, 0.1)["lean"] == 0.0  # low objects: more
    lifted = standing(bundle)
    lifted["transl"][:, 2] += 0.05
    assert _terms(bundle, lifted, 0.9)["legs"] > 0.0
    sunk = standing(bundle)
    sunk["transl"][:, 2] -= 0.05
    assert _terms(bundle, sunk, 0.9)["legs"] > 0.0  # the floor is not to be sunk into either
    body = bundle.bodies.get(BODY)
    with torch.no_grad():
        v = body(**{k: torch.as_tensor(x, dtype=torch.float32) for k, x in standing(bundle).items()}).vertices[0]
    head = v.numpy()[regions_of(body).head]
    box = trimesh.creation.box(np.ptp(head, 0) + 0.1).apply_translation((head.min(0) + head.max(0)) / 2)
    _, planes = convex_hull(box)
    far = trimesh.creation.box((0.2, 0.2, 0.2)).apply_translation([0.0, -2.0, 1.0])
    assert _terms(bundle, standing(bundle), 0.9, planes)["head"] > 0.0
    assert _terms(bundle, standing(bundle), 0.9, convex_hull(far)[1])["head"] == 0.0


def test_a_falling_body_is_brought_back_over_its_feet_with_its_hand_on_the_guide(bundle):
    body = bundle.bodies.get(BODY)
    start = tipped(bundle, 12.0)
    guide = guide_from_pose(bundle, start, "right")
    inp = OptimisationInput(params=start, prior_body_pose=start["body_pose"], guide_vertices=guide,
                            object_centre=guide.mean(1), horizontal_directions=np.array([[0.0, -1.0, 0.0]]),
                            side="right")
    regions = regions_of(body)

    def measure(params: dict) -> dict:
        with torch.no_grad():
            out = body(**{k: torch.as_tensor(v, dtype=torch.float32) for k, v in params.items()})
        return plausibility(out.vertices[0].double().numpy(), body.faces, out.joints[0, :55].double().numpy(),
                            regions)

    assert not measure(start)["balanced"]
    for profile in (PROFILES["fast"].capped(150), PROFILES["paper"].capped(150)):  # floored or not
        res = optimise(body, sets_for(bundle, "right"), inp, None, profile)
        after = measure(res.params)
        assert after["balanced"] and after["balance_margin_cm"] > 1.0, profile.name
        assert after["left_leg_supported"] and after["right_leg_supported"], profile.name
        with torch.no_grad():
            lowest = body(**{k: torch.as_tensor(v, dtype=torch.float32) for k, v in res.params.items()}).vertices
        assert abs(float(lowest[..., 2].min())) < 0.02, profile.name
        reach = np.linalg.norm(guide_from_pose(bundle, res.params, "right") - guide, axis=-1).mean()
        assert reach < 0.005, f"{profile.name}: hand {reach * 1000:.1f} mm from the guide"
