"""Stage 2 as Gauss–Newton: the grasping arm (shoulder, elbow, wrist) and fingers fitted to the guiding hand.

Stage 2's objective (:mod:`~service.core.wholebody.objective`) is a weighted least-squares problem: the hand's vertex
errors to its guide, and the arm joints held to their stage-1 rotations. :class:`HandChain` gives its exact Jacobian,
so damped Gauss–Newton reaches the fit in a few iterations, where Adam takes a hundred or more
(docs/decisions/wholebody-speed-profile.md).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from service.core.bodies.subset import SubsetSmplx
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle, unwrap_axis_angle
from service.core.wholebody.hand_chain import HandChain, chain_theta, with_chain_theta

Progress = Callable[[str, int, int], None]


def hand_fit(model: SubsetSmplx, side: str, params: dict[str, torch.Tensor], guide: torch.Tensor,
             emphasis: np.ndarray, *, hand_weight: float, emphasis_factor: float,
             arm_weights: tuple[float, float, float], iterations: int, done_m: float,
             progress: Progress | None = None) -> tuple[dict[str, torch.Tensor], int]:
    """Fit the hand vertices of ``model`` (the grasping hand's subset) to ``guide`` [N, H, 3] → (params, iterations).

    Minimises, per sample, ``hand_weight`` · (mean squared vertex error + ``emphasis_factor`` · the same over the
    ``emphasis`` vertices) + Σ ``arm_weights`` · mean squared rotation change of shoulder, elbow and wrist (their
    axis-angle of R₀ᵀR). Stops when every sample's RMS vertex error is below ``done_m``, after ``iterations``, or
    when no sample's step lowers its cost even at the largest damping."""
    chain = HandChain(model, side)
    n, h = guide.shape[:2]
    dtype = model.shaped.dtype
    guide = guide.to(dtype)
    per_vertex = torch.full((h,), hand_weight / (3.0 * h), dtype=dtype)
    if len(emphasis):
        per_vertex[torch.as_tensor(emphasis)] += hand_weight * emphasis_factor / (3.0 * len(emphasis))
    kk = len(chain.joints)
    prior_w = torch.zeros(3 * kk, dtype=dtype)
    for slot, w in enumerate(arm_weights):
        prior_w[3 * slot:3 * slot + 3] = w / 3.0
    rows = torch.arange(h)
    axes = torch.eye(3, dtype=dtype)
    theta = chain_theta(params, side)
    r0_t = axis_angle_to_matrix(theta).transpose(-1, -2)
    eye = torch.eye(3 * kk, dtype=dtype)

    def cost_of(state: dict[str, torch.Tensor], th: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        err = state["vertices"] - guide  # [N, H, 3]
        prior = matrix_to_axis_angle(r0_t @ axis_angle_to_matrix(th)).reshape(n, -1)
        cost = (per_vertex[None, :, None] * err ** 2).sum((1, 2)) + (prior_w * prior ** 2).sum(1)
        return err, prior, cost

    with torch.no_grad():
        state = chain.pose(with_chain_theta(params, theta, side), side)
        err, prior, cost = cost_of(state, theta)
        lam = torch.full((n,), 1e-3, dtype=dtype)
        it = 0
        for it in range(1, iterations + 1):
            if bool((err.pow(2).sum(-1).mean(1).sqrt() < done_m).all()):
                it -= 1
                break
            a_mat = torch.diag_embed(prior_w.expand(n, -1)).clone()
            g_vec = prior_w * prior
            for c in range(3):
                jac = chain.jacobian(state, axes[c].expand(n, h, 3), rows)  # ∂v_c/∂δ [N, H, 3K]
                wj = per_vertex[None, :, None] * jac
                a_mat = a_mat + torch.einsum("bhi,bhj->bij", wj, jac)
                g_vec = g_vec + torch.einsum("bh,bhi->bi", err[..., c], wj)
            diag = torch.diag_embed(torch.diagonal(a_mat, dim1=1, dim2=2))
            step = -torch.linalg.solve(a_mat + lam[:, None, None] * diag + 1e-12 * eye, g_vec[..., None])[..., 0]
            th_new = unwrap_axis_angle(matrix_to_axis_angle(axis_angle_to_matrix(theta)
                                                            @ axis_angle_to_matrix(step.reshape(n, kk, 3))), theta)
            state_new = chain.pose(with_chain_theta(params, th_new, side), side)
            err_new, prior_new, cost_new = cost_of(state_new, th_new)
            better = cost_new < cost
            lam = torch.where(better, lam / 3.0, lam * 4.0).clamp(1e-9, 1e6)
            if not bool(better.any()):
                if bool((lam >= 1e6).all()):
                    break
                continue
            keep = better.reshape(-1, 1, 1)
            theta = torch.where(keep, th_new, theta)
            state = {k: torch.where(better.reshape(-1, *([1] * (v.dim() - 1))), state_new[k], v)
                     for k, v in state.items()}
            err = torch.where(keep, err_new, err)
            prior = torch.where(better[:, None], prior_new, prior)
            cost = torch.where(better, cost_new, cost)
            if progress is not None:
                progress("optimisation:stage2", it, iterations)
    return with_chain_theta(params, theta, side), it
