"""Vertex masses and the per-joint centre of mass against the volumetric centroid of the posed mesh and the
mass-weighted mean of its skinned vertices."""

from __future__ import annotations

import numpy as np
import torch

from service.core.bodies.mass import JointMasses, vertex_masses
from service.core.plausibility import volume_centroid
from service.core.reach.pipeline import body_skinner, vertex_masses_of

BODY = "standin-smplx-neutral"


def test_vertex_masses_put_the_rest_centre_of_mass_where_the_volume_is(bundle):
    body = bundle.bodies.get(BODY)
    rest = body.model.v_template.detach().double().numpy()
    m = vertex_masses(rest, body.faces)
    assert m.shape == (len(rest),) and (m >= 0).all() and abs(m.sum() - 1.0) < 1e-12
    assert np.linalg.norm(m @ rest - volume_centroid(rest, body.faces)) < 0.005
    sub = np.arange(0, len(rest), 17)
    ms = vertex_masses(rest, body.faces, sub)
    assert ms.shape == (len(sub),) and np.linalg.norm(ms @ rest[sub] - volume_centroid(rest, body.faces)) < 0.01


def test_joint_masses_give_the_skinned_centre_of_mass_in_any_pose(bundle):
    body = bundle.bodies.get(BODY)
    skin, _ = body_skinner(body)
    gen = torch.Generator().manual_seed(0)
    aa = 0.4 * torch.randn(3, 55, 3, generator=gen)
    from service.core.rotations import axis_angle_to_matrix

    rot = axis_angle_to_matrix(aa)
    betas = torch.randn(3, 10, generator=gen)
    gender = torch.zeros(3, dtype=torch.long)
    g_rot, pos, rest = skin.fk(rot, betas, gender)
    verts = skin.skin(g_rot, pos, rest, betas, gender)
    m = vertex_masses_of(body)
    jm = JointMasses.of(m, skin.weights, skin.rest_vertices(betas, gender), rest)
    assert torch.allclose(jm.mass.sum(1), torch.ones(3), atol=1e-5)
    com = jm.centre(g_rot, pos)
    torch.testing.assert_close(com, (m[None, :, None] * verts).sum(1), atol=2e-5, rtol=0)
    for i in range(3):  # and near the posed mesh's own volumetric centroid
        exact = volume_centroid(verts[i].double().numpy(), body.faces)
        assert np.linalg.norm(com[i].double().numpy() - exact) < 0.02
