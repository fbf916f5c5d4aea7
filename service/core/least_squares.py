"""Batched Levenberg–Marquardt with a Tikhonov prior on the accumulated step, for the small pose problems of the
reach correction: each sample of the batch has its own damping and keeps its state when a step does not lower its
cost."""

from __future__ import annotations

from collections.abc import Callable

import torch

State = tuple[torch.Tensor, ...]  # tensors with the batch first


def levenberg_marquardt(residuals: Callable[[State], tuple[torch.Tensor, torch.Tensor]],
                        apply: Callable[[State, torch.Tensor], State], state: State, prior: torch.Tensor, *,
                        steps: int, damping: float, max_block: float, block: int = 3,
                        done: Callable[[torch.Tensor], bool] | None = None) -> State:
    """Minimise |r(x)|² + Σ prior·a² over the increments a accumulated from ``state`` (``residuals`` gives r [B, R]
    and dr/da [B, R, K]; ``apply`` moves a state by increments [B, K]). Each ``block`` of the step is shortened to
    at most ``max_block``; damping ×0.3 after an accepted step, ×10 (and the step undone) otherwise; stops early once
    ``done(r)``."""
    r, jac = residuals(state)
    n, k = jac.shape[0], jac.shape[2]
    dtype = jac.dtype
    acc = torch.zeros(n, k, dtype=dtype)
    cost = (r * r).sum(1)
    mu = torch.full((n, 1), damping, dtype=dtype)
    eye = torch.eye(k, dtype=dtype)
    for _ in range(steps):
        if done is not None and done(r):
            break
        jt = jac.transpose(1, 2)
        lhs = jt @ jac + torch.diag_embed(prior.expand(n, -1)) + mu[:, :, None] * eye
        rhs = -(jt @ r[..., None])[..., 0] - prior * acc
        delta = torch.linalg.solve(lhs, rhs).reshape(n, -1, block)
        norm = delta.norm(dim=-1, keepdim=True)
        delta = (delta * (max_block / norm.clamp_min(max_block))).reshape(n, k)
        cand = apply(state, delta)
        cand_acc = acc + delta
        r2, jac2 = residuals(cand)
        cost2 = (r2 * r2).sum(1) + (prior * cand_acc * cand_acc).sum(1)
        ok = cost2 < cost
        state = tuple(torch.where(ok.reshape(-1, *([1] * (c.dim() - 1))), c, s) for c, s in zip(cand, state,
                                                                                                  strict=True))
        acc = torch.where(ok[:, None], cand_acc, acc)
        r = torch.where(ok[:, None], r2, r)
        jac = torch.where(ok[:, None, None], jac2, jac)
        cost = torch.where(ok, cost2, cost)
        mu = torch.where(ok[:, None], mu * 0.3, mu * 10.0)
    return state
