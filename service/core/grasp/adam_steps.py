"""The polish's gradient steps, compiled: Adam on each grasp's MANO parameters against contact and penetration terms.

The loss of one grasp (distances in metres, sums over hand vertices; :class:`~service.core.grasp.pipeline.PolishConfig`
holds the weights):

* penetration: w_pen·Σ (p + q·p²), p = relu(−sd − margin), sd the object's signed distance (:mod:`plane_grid`);
* attraction: w_attract·Σ_attracted relu(sd − target), the attracted vertices being the palmar ones within a radius
  of the surface at the first step;
* direction: w_dir·(1 − d·t), d the palm direction (unit vector between two annotated vertices), t the target;
* prior: Σ_c prior_c·(x_c − x0_c)² over the 51 parameters (root, fingers, translation);
* receptacle (optional): w_receptacle·Σ relu(−R(world(v))), R the receptacle's signed-distance grid.

Its gradient is written out: per vertex from the terms above (the plane distance's gradient is the plane's normal, the
grid's the trilinear derivative), then back through skinning and the kinematic tree
(:func:`~service.core.bodies.skinning_kernels.params_backward`). Adam as ``torch.optim.Adam`` with per-column learning
rates decayed linearly over the steps. One grasp at a time in float64: at the service's batch sizes the compiled
loops cost a fraction of the batched torch operations' dispatch.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from service.core.bodies.hand_kernels import compiled_hand
from service.core.bodies.lean_mano import SkinnedHand
from service.core.bodies.skinning_kernels import params_backward, posed_vertices
from service.core.geometry.distance_field import ForbiddenGrid, trilinear_gradient
from service.core.geometry.plane_grid import PlaneGrid, plane_signed


def adam_polish(hand: SkinnedHand, palm_pair: tuple[int, int], inner: np.ndarray, surface: PlaneGrid,
                go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor, target: torch.Tensor, *, steps: int,
                lr: np.ndarray, prior: np.ndarray, final_lr_fraction: float, pen_margin: float, pen_quadratic: float,
                attract_radius: float, attract_target: float, w_pen: float, w_attract: float, w_dir: float,
                w_receptacle: float, forbidden: ForbiddenGrid | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``steps`` Adam steps on B grasps (right-hand MANO go [B,3], hp [B,45], tr [B,3]; target palm directions
    [B,3]) → (go, hp, tr). ``lr`` and ``prior`` [51] are per parameter column (go, hp, tr); ``inner`` [V] marks
    the vertices that may be attracted; ``forbidden`` is the receptacle (weighted by ``w_receptacle``)."""
    x = torch.cat([go, hp, tr], 1).detach().double().numpy().copy()
    t = target.detach().double().numpy()
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    f = forbidden or ForbiddenGrid.none()
    _adam(x, np.ascontiguousarray(t), *compiled_hand(hand).arrays(), int(palm_pair[0]), int(palm_pair[1]),
          np.asarray(inner, dtype=np.bool_), *surface.arrays(), int(steps), np.asarray(lr, np.float64),
          np.asarray(prior, np.float64), float(final_lr_fraction), float(pen_margin), float(pen_quadratic),
          float(attract_radius), float(attract_target), float(w_pen), float(w_attract), float(w_dir),
          float(w_receptacle), *f.arrays())
    out = torch.from_numpy(x).to(go.dtype)
    return out[:, :3].contiguous(), out[:, 3:48].contiguous(), out[:, 48:].contiguous()


@numba.njit(cache=True)
def vertex_gradient(v: np.ndarray, target: np.ndarray, palm_a: int, palm_b: int, inner: np.ndarray, attract: np.ndarray,
                    first: bool, grid: np.ndarray, planes: np.ndarray, shift: np.ndarray, hi: np.ndarray,
                    strides: np.ndarray, inv_res: float, pen_margin: float, pen_quadratic: float, attract_radius: float,
                    attract_target: float, w_pen: float, w_attract: float, w_dir: float, w_receptacle: float,
                    volume: np.ndarray, vol_lo: np.ndarray, vol_inv_res: float, mirror_x: bool, origin: np.ndarray,
                    grad: np.ndarray) -> float:
    """The loss of one posed hand v [V,3] (module docstring; without the prior) and its gradient in the vertices
    into grad [V,3]. With ``first``, the attracted vertices are chosen into ``attract`` [V] first."""
    loss = 0.0
    forbid = volume.shape[0] > 0
    for i in range(len(v)):
        x, y, z = v[i, 0], v[i, 1], v[i, 2]
        sd, f = plane_signed(x, y, z, grid, planes, shift, hi, strides, inv_res)
        if first:
            attract[i] = inner[i] and abs(sd) < attract_radius
        g_sd = 0.0
        pen = -sd - pen_margin
        if pen > 0.0:
            loss += w_pen * (pen + pen_quadratic * pen * pen)
            g_sd -= w_pen * (1.0 + 2.0 * pen_quadratic * pen)
        if attract[i] and sd - attract_target > 0.0:
            loss += w_attract * (sd - attract_target)
            g_sd += w_attract
        grad[i, 0], grad[i, 1], grad[i, 2] = g_sd * planes[f, 0], g_sd * planes[f, 1], g_sd * planes[f, 2]
        if forbid:
            wx = -x if mirror_x else x
            r, gx, gy, gz = trilinear_gradient(wx + origin[0], y + origin[1], z + origin[2], volume, vol_lo,
                                               vol_inv_res)
            if r < 0.0:
                loss -= w_receptacle * r
                grad[i, 0] -= w_receptacle * (-gx if mirror_x else gx)
                grad[i, 1] -= w_receptacle * gy
                grad[i, 2] -= w_receptacle * gz
    u = v[palm_b] - v[palm_a]
    norm = max(np.sqrt((u * u).sum()), 1e-12)
    d = u / norm
    loss += w_dir * (1.0 - (d * target).sum())
    g_d = -w_dir * target
    g_u = (g_d - d * (d * g_d).sum()) / norm
    grad[palm_b] += g_u
    grad[palm_a] -= g_u
    return loss


@numba.njit(cache=True)
def _adam(x, target, rest_vertices, rest_joints, parents, weight_joints, weights, pose_dirs, palm_a, palm_b, inner,
          grid, planes, shift, hi, strides, inv_res, steps, lr, prior, final_lr_fraction, pen_margin, pen_quadratic,
          attract_radius, attract_target, w_pen, w_attract, w_dir, w_receptacle, volume, vol_lo, vol_inv_res,
          mirror_x, origin) -> None:
    """The polish's Adam steps on every grasp's parameters x [B, 51] (updated in place)."""
    n_j, n_v = len(parents), len(rest_vertices)
    beta1, beta2, eps = 0.9, 0.999, 1e-8  # torch.optim.Adam's defaults
    decay = (1.0 - final_lr_fraction) / max(steps - 1, 1)
    rot, glob, pos = np.empty((n_j, 3, 3)), np.empty((n_j, 3, 3)), np.empty((n_j, 3))
    d_glob, d_rot, d_pos = np.empty((n_j, 3, 3)), np.empty((n_j, 3, 3)), np.empty((n_j, 3))
    v, grad_v = np.empty((n_v, 3)), np.empty((n_v, 3))
    attract = np.zeros(n_v, np.bool_)
    g = np.empty(x.shape[1])
    go, hp, tr = np.empty(3), np.empty((n_j - 1, 3)), np.empty(3)
    for b in range(x.shape[0]):
        x0 = x[b].copy()
        m1, m2 = np.zeros(x.shape[1]), np.zeros(x.shape[1])
        for k in range(steps):
            go[:] = x[b, :3]
            for j in range(n_j - 1):
                hp[j] = x[b, 3 + 3 * j:6 + 3 * j]
            tr[:] = x[b, 3 * n_j:]
            posed_vertices(go, hp, tr, rest_vertices, rest_joints, parents, weight_joints, weights, pose_dirs, rot,
                           glob, pos, v)
            vertex_gradient(v, target[b], palm_a, palm_b, inner, attract, k == 0, grid, planes, shift, hi, strides,
                            inv_res, pen_margin, pen_quadratic, attract_radius, attract_target, w_pen, w_attract,
                            w_dir, w_receptacle, volume, vol_lo, vol_inv_res, mirror_x, origin, grad_v)
            params_backward(go, hp, rest_vertices, rest_joints, parents, weight_joints, weights, pose_dirs, rot, glob,
                            grad_v, d_glob, d_pos, d_rot, g)
            step = (1.0 - decay * k) / (1.0 - beta1 ** (k + 1))
            unbias = np.sqrt(1.0 - beta2 ** (k + 1))
            for c in range(x.shape[1]):
                gc = g[c] + 2.0 * prior[c] * (x[b, c] - x0[c])
                m1[c] = beta1 * m1[c] + (1.0 - beta1) * gc
                m2[c] = beta2 * m2[c] + (1.0 - beta2) * gc * gc
                x[b, c] -= lr[c] * step * m1[c] / (np.sqrt(m2[c]) / unbias + eps)
