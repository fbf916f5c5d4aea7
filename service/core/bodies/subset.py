"""SMPL-X skinning of a vertex subset, for optimisers whose losses read only a few thousand of the body's vertices.

With the shape (betas, expression) fixed, the shaped template and the rest joints are computed once; each forward
then costs a Rodrigues per joint, the kinematic chain and linear blend skinning of the chosen vertices only. Pose
correctives (``posedirs``) are applied to the subset when the model has any (the stand-in has none). On the CPU the
forward and its gradient are the compiled kernels of :mod:`~service.core.bodies.skinning_kernels` (at the whole-body
optimiser's batch sizes torch's operations cost more in dispatch than in arithmetic); elsewhere, and with
``compiled=False``, torch's: the kinematic chain by pointer doubling (4 batched 4×4 products instead of 55
sequential ones). Both equal the ``smplx`` library's vertices at those indices (checked to 1e-5 m in the tests).
"""

from __future__ import annotations

import numpy as np
import torch

from service.core.bodies.kinematics import KinematicTree, blend_skin
from service.core.bodies.layout import full_pose
from service.core.bodies.models import SmplxBody
from service.core.bodies.skinning_kernels import batch_backward, blend_rows, check_parents, posed_batch, sparse_weights
from service.core.cache import once_per
from service.core.rotations import axis_angle_to_matrix


class _CompiledSkin(torch.autograd.Function):
    """(full pose [B,J,3], transl [B,3]) → (vertices [B,S,3], joints [B,J,3]) by the compiled kernels, in float64."""

    @staticmethod
    def forward(ctx, aa: torch.Tensor, transl: torch.Tensor, arrays: tuple) -> tuple[torch.Tensor, torch.Tensor]:
        a = np.ascontiguousarray(aa.detach().to(torch.float64).numpy())
        t = np.ascontiguousarray(transl.detach().to(torch.float64).numpy())
        b, nj = a.shape[:2]
        rot, glob = np.empty((b, nj, 3, 3)), np.empty((b, nj, 3, 3))
        pos, out = np.empty((b, nj, 3)), np.empty((b, arrays[0].shape[1], 3))
        posed_batch(a, t, *arrays, rot, glob, pos, out)
        ctx.state = (a, rot, glob, arrays)
        return torch.from_numpy(out).to(aa.dtype), torch.from_numpy(pos).to(aa.dtype)

    @staticmethod
    def backward(ctx, grad_v: torch.Tensor | None, grad_j: torch.Tensor | None):
        a, rot, glob, arrays = ctx.state
        b, nj = a.shape[:2]
        gv = (np.zeros((b, arrays[0].shape[1], 3)) if grad_v is None
              else np.ascontiguousarray(grad_v.detach().to(torch.float64).numpy()))
        gj = np.zeros((b, nj, 3)) if grad_j is None else np.ascontiguousarray(grad_j.detach().to(torch.float64).numpy())
        out = np.empty((b, 3 * nj + 3))
        batch_backward(a, *arrays, rot, glob, gv, gj, out)
        g = torch.from_numpy(out)
        dtype = (grad_v if grad_v is not None else grad_j).dtype
        return g[:, :3 * nj].reshape(b, nj, 3).to(dtype), g[:, 3 * nj:].to(dtype), None


def _shape_blend(body: SmplxBody) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, bool]:
    """Once per body model: the shape and expression directions [V, 3, L], the template's rest joints [J, 3] and their
    directions [J, 3, L] (the joint regressor applied to the template and to each direction, so that a shape's rest
    joints cost no pass over the mesh), and whether the model has pose correctives."""
    m = body.model

    def build() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, bool]:
        with torch.no_grad():
            dirs = torch.cat([m.shapedirs, m.expr_dirs], -1) if hasattr(m, "expr_dirs") else m.shapedirs
            return (dirs, m.J_regressor @ m.v_template, torch.einsum("jv,vkl->jkl", m.J_regressor, dirs),
                    bool(m.posedirs.abs().max() > 0))

    return once_per(body, "subset-shape-blend", build)


class SubsetSmplx(torch.nn.Module):
    """Poses a fixed-shape SMPL-X body and returns only the vertices ``indices`` (all 55 joints too).

    ``betas`` [B, 10] (or [10]) and ``expression`` are fixed at construction; the batch size is that of betas.
    ``compiled`` (on the CPU) poses with the compiled kernels; off, with torch's operations.
    """

    def __init__(self, body: SmplxBody, indices: np.ndarray, betas=None, expression=None, batch: int = 1,
                 compiled: bool = True):
        super().__init__()
        m = body.model
        dtype = m.v_template.dtype
        betas = torch.zeros(batch, 10, dtype=dtype) if betas is None else torch.as_tensor(
            np.asarray(betas) if not isinstance(betas, torch.Tensor) else betas, dtype=dtype).reshape(-1, 10)
        batch = max(batch, betas.shape[0])
        betas = betas.expand(batch, -1)
        dirs, j_template, j_dirs, has_posedirs = _shape_blend(body)
        n_expr = dirs.shape[-1] - 10
        expression = torch.zeros(batch, n_expr, dtype=dtype) if expression is None else torch.as_tensor(
            np.asarray(expression) if not isinstance(expression, torch.Tensor) else expression,
            dtype=dtype).reshape(-1, n_expr).expand(batch, -1)
        shape = torch.cat([betas, expression], 1)
        self.indices = torch.as_tensor(np.asarray(indices), dtype=torch.long)
        with torch.no_grad():
            self.register_buffer("rest_joints", j_template[None] + torch.einsum("bl,jkl->bjk", shape, j_dirs))
            shaped = m.v_template[self.indices][None] + torch.einsum("bl,vkl->bvk", shape, dirs[self.indices])
            self.register_buffer("shaped", shaped.contiguous())
            self.register_buffer("weights", m.lbs_weights[self.indices].contiguous())
            if has_posedirs:
                posedirs = m.posedirs.reshape(m.posedirs.shape[0], -1, 3)[:, self.indices]  # [P, S, 3]
                has_posedirs = bool(posedirs.abs().max() > 0)
                posedirs = posedirs.reshape(posedirs.shape[0], -1).contiguous()
            self.has_posedirs = has_posedirs
            self.register_buffer("posedirs", posedirs if has_posedirs else torch.zeros(0, 0, dtype=dtype))
        self.parents = m.parents.clone()
        self.tree = KinematicTree(self.parents.tolist())
        self.batch = batch
        self.faces = body.faces
        self.compiled = compiled
        self._kernel_arrays: tuple | None = None

    def kernel_arrays(self) -> tuple:
        """The rest geometry in the kernels' argument order (float64), rebuilt when a buffer is replaced."""
        key = (self.shaped.data_ptr(), self.rest_joints.data_ptr(), self.weights.data_ptr(), self.shaped.shape)
        if self._kernel_arrays is None or self._kernel_arrays[0] != key:
            wj, w = sparse_weights(self.weights.detach().cpu().double().numpy())
            pd = (blend_rows(self.posedirs.detach().cpu().double().numpy()) if self.has_posedirs
                  else np.zeros((0, 3, 0)))
            arrays = (np.ascontiguousarray(self.shaped.detach().cpu().double().numpy()),
                      np.ascontiguousarray(self.rest_joints.detach().cpu().double().numpy()),
                      check_parents(self.parents.numpy()), wj, w, pd)
            self._kernel_arrays = (key, arrays)
        return self._kernel_arrays[1]

    def forward(self, **pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertices [B, S, 3] and joints [B, 55, 3] for the SMPL-X pose parameters plus ``transl``."""
        b = self.batch
        dtype = self.shaped.dtype
        transl = pose.get("transl")
        if self.compiled and self.shaped.device.type == "cpu":
            t = torch.zeros(b, 3, dtype=dtype) if transl is None else transl.reshape(b, 3).to(dtype)
            return _CompiledSkin.apply(full_pose(pose, b, dtype), t, self.kernel_arrays())
        rot = axis_angle_to_matrix(full_pose(pose, b, dtype))  # [B, 55, 3, 3]
        g_rot, joints = self.tree.chain(rot, self.rest_joints)
        verts = self.shaped
        if self.has_posedirs:
            feat = (rot[:, 1:] - torch.eye(3, dtype=dtype)).reshape(b, -1)
            verts = verts + (feat @ self.posedirs).reshape(b, -1, 3)
        out = blend_skin(self.weights, g_rot, joints, self.rest_joints, verts)
        if transl is not None:
            out = out + transl.reshape(b, 1, 3)
            joints = joints + transl.reshape(b, 1, 3)
        return out, joints
