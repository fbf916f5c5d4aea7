"""SMPL-X skinning of a vertex subset, for optimisers whose losses read only a few thousand of the body's vertices.

With the shape (betas, expression) fixed, the shaped template and the rest joints are computed once; each forward
then costs a Rodrigues per joint, the kinematic chain by pointer doubling (4 batched 4×4 products instead of 55
sequential ones), and linear blend skinning of the chosen vertices only. Pose correctives
(``posedirs``) are applied to the subset when the model has any (the stand-in has none). The result equals the
``smplx`` library's vertices at those indices (checked to 1e-5 m in the tests).
"""

from __future__ import annotations

import numpy as np
import torch

from service.core.bodies.kinematics import KinematicTree, blend_skin
from service.core.bodies.layout import full_pose
from service.core.bodies.models import SmplxBody
from service.core.rotations import axis_angle_to_matrix


class SubsetSmplx(torch.nn.Module):
    """Poses a fixed-shape SMPL-X body and returns only the vertices ``indices`` (all 55 joints too).

    ``betas`` [B, 10] (or [10]) and ``expression`` are fixed at construction; the batch size is that of betas.
    """

    def __init__(self, body: SmplxBody, indices: np.ndarray, betas=None, expression=None, batch: int = 1):
        super().__init__()
        m = body.model
        dtype = m.v_template.dtype
        betas = torch.zeros(batch, 10, dtype=dtype) if betas is None else torch.as_tensor(
            np.asarray(betas) if not isinstance(betas, torch.Tensor) else betas, dtype=dtype).reshape(-1, 10)
        batch = max(batch, betas.shape[0])
        betas = betas.expand(batch, -1)
        dirs = torch.cat([m.shapedirs, m.expr_dirs], -1) if hasattr(m, "expr_dirs") else m.shapedirs
        n_expr = dirs.shape[-1] - 10
        expression = torch.zeros(batch, n_expr, dtype=dtype) if expression is None else torch.as_tensor(
            np.asarray(expression) if not isinstance(expression, torch.Tensor) else expression,
            dtype=dtype).reshape(-1, n_expr).expand(batch, -1)
        shape = torch.cat([betas, expression], 1)
        self.indices = torch.as_tensor(np.asarray(indices), dtype=torch.long)
        with torch.no_grad():
            shaped = m.v_template[None] + torch.einsum("bl,vkl->bvk", shape, dirs)
            self.register_buffer("rest_joints", torch.einsum("jv,bvk->bjk", m.J_regressor, shaped))
            self.register_buffer("shaped", shaped[:, self.indices].contiguous())
            self.register_buffer("weights", m.lbs_weights[self.indices].contiguous())
            posedirs = m.posedirs.reshape(m.posedirs.shape[0], -1, 3)[:, self.indices]  # [P, S, 3]
            self.has_posedirs = bool(posedirs.abs().max() > 0)
            self.register_buffer("posedirs", posedirs.reshape(posedirs.shape[0], -1).contiguous())
        self.parents = m.parents.clone()
        self.tree = KinematicTree(self.parents.tolist())
        self.batch = batch
        self.faces = body.faces

    def forward(self, **pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertices [B, S, 3] and joints [B, 55, 3] for the SMPL-X pose parameters plus ``transl``."""
        b = self.batch
        dtype = self.shaped.dtype
        rot = axis_angle_to_matrix(full_pose(pose, b, dtype))  # [B, 55, 3, 3]
        g_rot, joints = self.tree.chain(rot, self.rest_joints)
        verts = self.shaped
        if self.has_posedirs:
            feat = (rot[:, 1:] - torch.eye(3, dtype=dtype)).reshape(b, -1)
            verts = verts + (feat @ self.posedirs).reshape(b, -1, 3)
        out = blend_skin(self.weights, g_rot, joints, self.rest_joints, verts)
        transl = pose.get("transl")
        if transl is not None:
            out = out + transl.reshape(b, 1, 3)
            joints = joints + transl.reshape(b, 1, 3)
        return out, joints
