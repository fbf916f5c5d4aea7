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

from service.core.bodies.models import SmplxBody
from service.core.rotations import axis_angle_to_matrix

POSE_KEYS = ("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose",
             "right_hand_pose")


def _doubling_tables(parents: torch.Tensor) -> list[torch.Tensor]:
    """Ancestor tables for pointer doubling over the kinematic tree plus an identity slot (index J): table k maps
    each slot to its 2^k-th ancestor (J once past the root); as many tables as the tree is deep, in bits."""
    n = len(parents)
    anc = [n if p < 0 else int(p) for p in parents.tolist()] + [n]
    depth = [0] * n
    for j in range(1, n):
        depth[j] = depth[anc[j]] + 1
    tables = []
    for _ in range(max(depth).bit_length() + 1):
        tables.append(torch.tensor(anc, dtype=torch.long))
        anc = [anc[a] for a in anc]
    return tables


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
        self.register_buffer("_eye4", torch.eye(4, dtype=dtype)[None, None])
        self.register_buffer("_bottom", torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype).reshape(1, 1, 1, 4))
        self._ancestors = _doubling_tables(self.parents)
        self.batch = batch
        self.faces = body.faces

    def forward(self, **pose) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertices [B, S, 3] and joints [B, 55, 3] for the pose parameters of ``POSE_KEYS`` plus ``transl``."""
        b = self.batch
        dtype = self.shaped.dtype
        parts = []
        for key, n in zip(POSE_KEYS, (1, 21, 1, 1, 1, 15, 15), strict=True):
            v = pose.get(key)
            parts.append(torch.zeros(b, n, 3, dtype=dtype) if v is None else v.reshape(b, n, 3))
        rot = axis_angle_to_matrix(torch.cat(parts, 1))  # [B, 55, 3, 3]
        j = self.rest_joints
        rel = torch.cat([j[:, :1], j[:, 1:] - j[:, self.parents[1:]]], 1)
        # homogeneous local transforms [B, 56, 4, 4]; slot 55 is an identity that the root (and, after the
        # doubling steps, every joint) points to
        local = torch.cat([torch.cat([rot, rel[..., None]], 3), self._bottom.expand(b, 55, 1, 4)], 2)
        g = torch.cat([local, self._eye4.expand(b, 1, 4, 4)], 1)
        for anc in self._ancestors:  # pointer doubling: after step k each joint is relative to its 2^k-th ancestor
            g = g[:, anc] @ g
        g = g[:, :55]
        g_rot, g_t = g[:, :, :3, :3], g[:, :, :3, 3]
        joints = g_t
        a_t = g_t - (g_rot @ j[..., None])[..., 0]  # skinning transforms relative to the rest pose
        verts = self.shaped
        if self.has_posedirs:
            feat = (rot[:, 1:] - torch.eye(3, dtype=dtype)).reshape(b, -1)
            verts = verts + (feat @ self.posedirs).reshape(b, -1, 3)
        t = (self.weights @ torch.cat([g_rot.reshape(b, -1, 9), a_t], 2)).reshape(b, -1, 4, 3)  # [B, S, 4, 3]
        out = (t[:, :, :3] * verts[:, :, None, :]).sum(-1) + t[:, :, 3]
        transl = pose.get("transl")
        if transl is not None:
            out = out + transl.reshape(b, 1, 3)
            joints = joints + transl.reshape(b, 1, 3)
        return out, joints
