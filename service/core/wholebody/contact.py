"""The hand-contact stage: Levenberg–Marquardt over the grasping hand's fingers, wrist, elbow and shoulder against
the object's exact signed distance, framed by discrete snaps (docs/decisions/wholebody-contact-stage.md)."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle, unwrap_axis_angle
from service.core.wholebody.hand_chain import HandChain, chain_theta, with_chain_theta
from service.core.wholebody.hand_snap import (
    CONTACT_COARSE_SNAP,
    CONTACT_FINAL_SNAP,
    CONTACT_PRE_SNAP,
    HandSnapConfig,
    snap_hand,
)
from service.core.wholebody.index_sets import BodyIndexSets
from service.core.wholebody.poser import Poser
from service.core.wholebody.surface import Field, field_value_and_gradient

Progress = Callable[[str, int, int], None]
CONTACT_DTYPE = torch.float32  # the contact stage solves in this precision


@dataclass(frozen=True)
class ContactConfig:
    """Residuals, weights and schedule of the contact stage. Residuals are in millimetres (distances) and
    radians (pose changes); the objective is Σ weight·residual² per sample."""

    pen_margin_mm: float = 0.7  # every vertex deeper than this is pushed out (penetration counts from 1 mm)
    pen_soft_mm: float = 0.25  # the push sets in smoothly: s·softplus((−d − margin)/s), so the linear model
    # of each step sees the vertices about to go in
    w_pen: float = 30.0
    attract_target_mm: float = -0.3  # candidates are pulled until they are this deep (contact counts to −1 mm)
    attract_sigma_mm: float = 2.0  # the pull σ·(1 − exp(−gap/σ)) fades for vertices far from the surface
    attract_radius_mm: float = 15.0  # palm-side vertices within this of the surface are candidates
    closing_radius_mm: float = 30.0  # ... this far for a finger that touches nothing yet (it curls until it does)
    w_attract: float = 1.0
    w_receptacle: float = 30.0
    w_fingers: float = 300.0  # per squared radian of finger-joint change from the stage-2 pose
    w_wrist: float = 300.0
    w_arm: float = 3000.0  # shoulder and elbow (they move the wrist)
    max_move_mm: float = 2.0  # bound on any vertex's motion per iteration (where the linearisation holds)
    damping: float = 1e-2  # initial Levenberg–Marquardt damping (relative to the normal matrix's diagonal)
    cleanup: int = 3  # last iterations: push out only, hold the vertices already in contact
    cleanup_margin_mm: float = 0.6
    cleanup_pen_factor: float = 30.0  # the push is this much stronger in the clean-up
    cleanup_band_mm: float = 1.0
    snap: HandSnapConfig | None = field(default_factory=lambda: CONTACT_FINAL_SNAP)  # the discrete settle at the end
    # snaps before ``snap`` (only with it) that also reward vertices a few mm outside: fingers opened by the earlier
    # snap close again
    coarse: tuple[HandSnapConfig, ...] = field(default_factory=lambda: CONTACT_COARSE_SNAP)
    # a snap before the Levenberg–Marquardt steps: opens locked fingers and moves a stuck hand out, so that the steps
    # start from a free hand
    pre_snap: HandSnapConfig | None = field(default_factory=lambda: CONTACT_PRE_SNAP)


CONTACT = ContactConfig()


def _value_and_gradient(field_: Field, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A field's values [N, H] (m) at points v [N, H, 3] and their gradients [N, H, 3], in the stage's dtype
    (:func:`~service.core.wholebody.surface.field_value_and_gradient`; a field without its own is differentiated in
    float32)."""
    d, g = field_value_and_gradient(field_, v.detach().reshape(-1, 3).double().numpy(), dtype=torch.float32)
    return (torch.as_tensor(d, dtype=CONTACT_DTYPE).reshape(v.shape[:-1]),
            torch.as_tensor(g, dtype=CONTACT_DTYPE).reshape(v.shape))


class ContactStage:
    """Settles the grasping hand of a batch on the object: a snap that frees locked fingers and a stuck hand
    (:func:`snap_hand`), Levenberg–Marquardt steps over the 15 finger joints, wrist, elbow and shoulder, then snaps
    that close the fingers onto the metrics' ±1 mm contact band.

    Each step lowers Σ weight·residual² (:class:`ContactConfig`): penetrating vertices pushed out, near palm-side
    ones pulled onto the surface, receptacle vertices pushed out, each joint held to its start (:meth:`hold`), with
    the analytic Jacobian of :class:`HandChain` in a trust region; the last ``cleanup`` steps only push out, on
    distances calibrated to the metrics'. ``object_field`` is a signed distance differentiable in the points (an
    :class:`~service.core.wholebody.surface.ObjectSurface`)."""

    def __init__(self, poser: Poser, sets: BodyIndexSets, side: str, object_field: Field, *,
                 receptacle_field: Field | None = None, config: ContactConfig | None = None) -> None:
        self.config = config or CONTACT
        self.sets, self.side = sets, side
        self.object_field, self.receptacle_field = object_field, receptacle_field
        self.batch = len(poser.betas)
        self.model = copy.deepcopy(poser.hand_subset()).to(CONTACT_DTYPE)
        self.chain = HandChain(self.model, side)
        c = self.config
        self.prior_weights = torch.cat([torch.full((3,), c.w_arm), torch.full((3,), c.w_arm),
                                        torch.full((3,), c.w_wrist), torch.full((45,), c.w_fingers)]
                                       ).to(CONTACT_DTYPE)  # [3K]
        self.prior_rotations_t: torch.Tensor | None = None  # [N, K, 3, 3] R₀ᵀ of the pose :meth:`hold` set
        h = self.model.shaped.shape[1]
        self.palm_side = torch.zeros(h, dtype=torch.bool)
        self.palm_side[torch.as_tensor(sets.contact, dtype=torch.long)] = True
        finger = torch.as_tensor(sets.finger if len(sets.finger) == h else np.full(h, -1), dtype=torch.long)
        self.finger_masks = torch.stack([finger == k for k in range(5)])  # [5, H]
        self.probe = torch.arange(0, h, 3)  # the vertices whose motion the trust region bounds
        self.eye = torch.eye(3 * len(self.chain.joints), dtype=CONTACT_DTYPE)

    def theta(self, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """The optimised joints' rotations [N, K, 3] (shoulder, elbow, wrist, then the fingers)."""
        return chain_theta(p, self.side)

    def with_theta(self, p: dict[str, torch.Tensor], th: torch.Tensor) -> dict[str, torch.Tensor]:
        """``p`` with the optimised joints set to ``th``."""
        return with_chain_theta(p, th, self.side)

    def hold(self, theta0: torch.Tensor) -> None:
        """Make ``theta0`` [N, K, 3] the pose the prior holds the joints to (``run`` holds its start)."""
        self.prior_rotations_t = axis_angle_to_matrix(theta0).transpose(-1, -2)

    def distances(self, v: torch.Tensor) -> dict[str, torch.Tensor]:
        """Signed distances (mm) of the hand vertices v [N, H, 3] to the object (``d``) and the receptacle (``r``),
        with their gradients in the points (``gd``, ``gr``)."""
        d, g = _value_and_gradient(self.object_field, v)
        out = {"d": 1000.0 * d, "gd": g}
        if self.receptacle_field is not None:
            r, gr = _value_and_gradient(self.receptacle_field, v)
            out.update(r=1000.0 * r, gr=gr)
        return out

    def residuals(self, dist: dict, pull: torch.Tensor, margin: float, th: torch.Tensor, w_pen: float
                  ) -> tuple[dict[str, tuple[torch.Tensor, torch.Tensor, float]], torch.Tensor, torch.Tensor]:
        """Per-vertex residuals with their derivative with respect to the signed distance and their weight, the
        prior's residuals, and the cost per sample [N]."""
        c = self.config
        d = dist["d"]
        z = (-d - margin) / c.pen_soft_mm
        pen = c.pen_soft_mm * torch.nn.functional.softplus(z)
        dpen = -torch.sigmoid(z)
        gap = torch.relu(d - c.attract_target_mm)
        e = torch.exp(-gap / c.attract_sigma_mm)
        att = pull * c.attract_sigma_mm * (1.0 - e)
        res = {"pen": (pen, dpen, w_pen), "att": (att, pull * e * (gap > 0).to(d.dtype), c.w_attract)}
        if "r" in dist:
            rp = torch.relu(-dist["r"])
            res["rec"] = (rp, -(rp > 0).to(d.dtype), c.w_receptacle)
        prior = matrix_to_axis_angle(self.prior_rotations_t @ axis_angle_to_matrix(th)).reshape(self.batch, -1)
        cost = sum(w * (r ** 2).sum(1) for r, _, w in res.values()) + (self.prior_weights * prior ** 2).sum(1)
        return res, prior, cost

    def pulled(self, dist: dict, cleaning: bool) -> torch.Tensor:
        """Which vertices [N, H] (0/1) are pulled onto the surface: palm-side ones within ``attract_radius_mm``
        (``closing_radius_mm`` on a finger that touches nothing); in the clean-up, those already touching."""
        c = self.config
        d = dist["d"]
        if cleaning:  # hold what touches, pull nothing new
            return (self.palm_side[None] & (d < c.cleanup_band_mm)).to(d.dtype)
        touching = ((d <= 1.0)[:, None, :] & self.finger_masks[None]).any(-1)  # [N, 5]
        closing = (self.finger_masks[None] & ~touching[..., None]).any(1)  # vertices of fingers touching nothing
        radius = torch.where(closing, c.closing_radius_mm, c.attract_radius_mm)
        return (self.palm_side[None] & (d < radius)).to(d.dtype)

    def step(self, base: dict[str, torch.Tensor], theta: torch.Tensor, state: dict, dist: dict, lam: torch.Tensor,
             pull: torch.Tensor, margin: float, w_pen: float) -> tuple[torch.Tensor, dict, dict, torch.Tensor]:
        """One Levenberg–Marquardt iteration from ``theta`` (posed ``state``, distances ``dist``, damping ``lam``
        [N]); returns the new theta, state, distances and damping (each sample keeps its old ones unless its cost
        fell)."""
        c, chain, n, side = self.config, self.chain, self.batch, self.side
        kk = len(chain.joints)
        res, prior, cost = self.residuals(dist, pull, margin, theta, w_pen)
        # Gauss–Newton normal equations: J = ∂r/∂d · 1000·(u·∂v/∂δ) for each vertex residual, identity for the prior
        a_mat = torch.diag_embed(self.prior_weights.expand(n, -1)).clone()
        g_vec = self.prior_weights * prior
        for key, (r, dr, w) in res.items():
            rows = torch.nonzero((dr.abs() > 1e-6).any(0)).reshape(-1)  # vertices this term moves, any sample
            if len(rows) == 0:
                continue
            u = dist["gr" if key == "rec" else "gd"][:, rows]
            jac = 1000.0 * chain.jacobian(state, u, rows) * dr[:, rows, None]
            a_mat = a_mat + w * torch.einsum("bhi,bhj->bij", jac, jac)
            g_vec = g_vec + w * torch.einsum("bh,bhi->bi", r[:, rows], jac)
        diag = torch.diag_embed(torch.diagonal(a_mat, dim1=1, dim2=2))
        # a trust region: more damping until no vertex moves more than max_move (to first order:
        # Σ_k ω_k × (P_k − W_k·J_k), ω_k = R_k·δ_k); the damping that fits is where the next iteration starts
        lam_try = lam.clone()
        for _ in range(8):
            step = -torch.linalg.solve(a_mat + lam_try[:, None, None] * diag + 1e-9 * self.eye,
                                       g_vec[..., None])[..., 0]
            move = chain.motion(state, step.reshape(n, kk, 3), self.probe).norm(dim=-1).amax(1)
            too_far = move > c.max_move_mm
            if not bool(too_far.any()):
                break
            lam_try = torch.where(too_far, lam_try * 4.0, lam_try)
        step = step * torch.clamp(c.max_move_mm / move.clamp_min(1e-12), max=1.0)[:, None]
        lam = lam_try
        predicted = -(g_vec * step).sum(1) - 0.5 * (step[:, None] @ (a_mat @ step[..., None]))[:, 0, 0]
        step = step.reshape(n, kk, 3)
        th_new = unwrap_axis_angle(matrix_to_axis_angle(axis_angle_to_matrix(theta) @ axis_angle_to_matrix(step)),
                                   theta)
        state_new = chain.pose(self.with_theta(base, th_new), side)
        dist_new = self.distances(state_new["vertices"])
        _, _, cost_new = self.residuals(dist_new, pull, margin, th_new, w_pen)
        # gain ratio: the actual decrease over the one the quadratic model promised (its cost is Σw·r², its
        # gradient 2·g, its Hessian 2·A, so the promise is 2·predicted)
        gain = (cost - cost_new) / (2.0 * predicted).clamp_min(1e-12)
        better = cost_new < cost
        lam = torch.where(gain > 0.75, lam / 3.0, torch.where(gain < 0.25, lam * 2.0, lam)).clamp(1e-6, 1e4)
        lam = torch.where(better, lam, lam * 2.0).clamp(1e-6, 1e4)
        theta = torch.where(better[:, None, None], th_new, theta)
        state = {key: torch.where(better.reshape(-1, *([1] * (v.dim() - 1))), state_new[key], v)
                 for key, v in state.items()}
        dist = {key: torch.where(better.reshape(-1, *([1] * (v.dim() - 1))), dist_new[key], v)
                for key, v in dist.items()}
        return theta, state, dist, lam

    def run(self, params: dict[str, torch.Tensor], iterations: int, *, progress: Progress | None = None
            ) -> tuple[dict[str, torch.Tensor], int]:
        """The stage on the stage-2 parameters: the settled parameters (in their own dtype) and the number of
        Levenberg–Marquardt iterations run."""
        c, sets, side = self.config, self.sets, self.side
        out_dtype = params["transl"].dtype
        params = {k: v.to(CONTACT_DTYPE) for k, v in params.items()}
        if c.pre_snap is not None:
            params = snap_hand(self.model, params, sets, side, self.object_field, c.pre_snap,
                               receptacle_field=self.receptacle_field)
        theta0 = self.theta(params).clone()
        self.hold(theta0)
        calibrate = getattr(self.object_field, "calibrate", None)
        cleanup = min(c.cleanup, max(iterations - 1, 0))
        n_pull = iterations - cleanup
        theta = theta0.clone()
        state = self.chain.pose(self.with_theta(params, theta), side)
        dist = self.distances(state["vertices"])
        lam = torch.full((self.batch,), c.damping, dtype=CONTACT_DTYPE)
        it = -1
        pull = self.pulled(dist, False)
        for it in range(iterations):
            cleaning = it >= n_pull
            if cleaning and it == n_pull and calibrate is not None:
                calibrate(state["vertices"])
                dist = self.distances(state["vertices"])
            if not cleaning or it == n_pull:
                pull = self.pulled(dist, cleaning)
            margin = c.cleanup_margin_mm if cleaning else c.pen_margin_mm
            w_pen = c.w_pen * (c.cleanup_pen_factor if cleaning else 1.0)
            theta, state, dist, lam = self.step(params, theta, state, dist, lam, pull, margin, w_pen)
            if progress is not None:
                progress("optimisation:contact", it + 1, iterations)
        params = self.with_theta(params, theta)
        if c.snap is not None:
            for snap in (*c.coarse, c.snap):
                params = snap_hand(self.model, params, sets, side, self.object_field, snap,
                                   receptacle_field=self.receptacle_field)
        return {k: v.detach().to(out_dtype) for k, v in params.items()}, it + 1
