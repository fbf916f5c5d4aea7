"""Batched inverse kinematics of a :class:`~service.training.synth.reaches.starts.Batch`: Adam on global orient,
translation and the 21 body joints of :class:`~service.training.synth.reaches.body.SolverBody`.

Terms: wrist on target, arm direction, facing +z, no vertex below the floor and each foot (or kneeling knee) on it,
flat feet unless the style lifts the heels, centre of mass over the support (the lumped estimate corrected now and
then from the full smplx mesh), joint limits, gaze at the target, arms outside the torso, thigh and head capsules,
and the style prior (annealed).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from service.core.bodies.joints import ARM_CHAIN
from service.training.synth.reaches.balance import volume_centroid
from service.training.synth.reaches.body import SolverBody
from service.training.synth.reaches.capsules import TORSO_RADII, capsule_depth, torso_capsules
from service.training.synth.reaches.config import GENDERS, NUM_BODY, ReachSynthConfig
from service.training.synth.reaches.kit import body_kit
from service.training.synth.reaches.limits import joint_limits
from service.training.synth.reaches.posing import pose_smplx
from service.training.synth.reaches.starts import Batch

_, R_SHOULDER, R_ELBOW, R_WRIST = ARM_CHAIN["right"]
_, L_SHOULDER, L_ELBOW, _ = ARM_CHAIN["left"]


def _capsule_penalty(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Sum over points of the squared depth inside the capsules a-b, [N]."""
    return capsule_depth(points, a, b, radius).pow(2).sum((1, 2))


def _softmin(x: torch.Tensor, tau: float = 0.005) -> torch.Tensor:
    """A smooth minimum over the last axis (within about ``tau`` of the true one)."""
    return -tau * torch.logsumexp(-x / tau, dim=-1)


class Solver:
    """Batched inverse kinematics for one :class:`Batch`."""

    def __init__(self, batch: Batch, cfg: ReachSynthConfig) -> None:
        self.b = batch
        self.cfg = cfg
        self.body = SolverBody(batch)
        kit = self.body.kit
        f = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
        self.target = torch.zeros(len(batch.height), 3)
        self.target[:, 1] = f(batch.height)
        self.dir = f(batch.direction)
        lo, hi = joint_limits()
        self.lo, self.hi = f(np.nan_to_num(lo[1:], neginf=-10)), f(np.nan_to_num(hi[1:], posinf=10))
        self.start = f(batch.start)
        self.flat = f(batch.flat_feet)
        self.kneel = f(batch.kneel)
        sub_pos = {int(v): i for i, v in enumerate(kit.subset)}
        marks = [sub_pos[kit.gaze[0]], sub_pos[kit.gaze[1]], *(sub_pos[h] for h in kit.heels),
                 *(sub_pos[t] for t in kit.toes[:2])]  # back of head, between eyes, heels l/r, toes l/r
        groups = {"foot_l": kit.sub_foot[0], "foot_r": kit.sub_foot[1], "knee_l": kit.sub_leg_knee[0],
                  "knee_r": kit.sub_leg_knee[1], "leg_l": kit.sub_leg[0], "leg_r": kit.sub_leg[1],
                  "arm_l": kit.sub_arm_l, "arm_r": kit.sub_arm_r}
        idx, self.slices, start = [], {}, 0
        for name, m in groups.items():
            ids = np.nonzero(m)[0]
            idx.append(ids)
            self.slices[name] = slice(start, start + len(ids))
            start += len(ids)
        idx.append(np.array(marks))
        self.slices["marks"] = slice(start, start + len(marks))
        self.gather = torch.as_tensor(np.concatenate(idx))
        # per-joint prior weights of the style pose (spine, hips and knees carry the style)
        wp = np.full((NUM_BODY - 1, 3), 0.3)
        for j in (1, 2, 4, 5):
            wp[j - 1] = 1.0
        for j in (3, 6, 9):
            wp[j - 1] = 1.0
        for j in (16, 18, 13, 20):  # the resting arm keeps its style (own term, see losses)
            wp[j - 1] = 0.0
        self.rest_arm = torch.tensor([13, 18, 20]) - 1
        for j in (17, 19, 14):  # the reaching arm is free
            wp[j - 1] = 0.05
        self.prior_w = f(wp)
        self.floor_offset = torch.zeros(len(batch.height), 3)  # full-mesh lowest vertex minus the subset's
        self.ext = f(batch.extension)
        self.rest_dir = f(batch.rest_dir)
        J = self.body.J
        self.arm_len = (J[:, R_SHOULDER] - J[:, R_ELBOW]).norm(dim=1) + (J[:, R_ELBOW] - J[:, R_WRIST]).norm(dim=1)
        n = J.shape[0]
        self.torso_r = torch.tensor(TORSO_RADII).expand(n, -1)
        self.thigh_r = torch.tensor(0.065).expand(n, 2)
        self.head_r = torch.tensor(0.09).expand(n, 1)

    def losses(self, go: torch.Tensor, bp: torch.Tensor, tr: torch.Tensor, it_frac: float
               ) -> tuple[torch.Tensor, dict[str, torch.Tensor], tuple]:
        """Weighted total [N], the terms, and the posed body (R, T, vertices, centre of mass) at ``it_frac`` of the
        run (the style prior and flat-feet terms anneal)."""
        R, T, v, com = self.body.forward(go, bp, tr)
        L = {}
        wrist, elbow = T[:, R_WRIST], T[:, R_ELBOW]
        L["wrist"] = (wrist - self.target).pow(2).sum(1)
        d = elbow - wrist
        d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-9)
        L["dir"] = (d - self.dir).pow(2).sum(1)
        L["facing"] = R[:, 0, 0, 2].pow(2) + torch.relu(-R[:, 0, 2, 2])
        v = v + self.floor_offset[:, None]
        y = v[..., 1]
        L["below"] = torch.relu(-y).pow(2).sum(1)
        g = v[:, self.gather]
        sl = self.slices
        gy = g[..., 1]
        foot_min = torch.stack([_softmin(gy[:, sl["foot_l"]]), _softmin(gy[:, sl["foot_r"]])], 1)
        L["feet"] = foot_min.pow(2).sum(1)
        knee_min = torch.stack([_softmin(gy[:, sl["knee_l"]]), _softmin(gy[:, sl["knee_r"]])], 1)
        L["kneel"] = (self.kneel * knee_min.pow(2)).sum(1)
        mk = g[:, sl["marks"]]
        L["flat"] = (self.flat * (mk[:, 2:4, 1].pow(2) + mk[:, 4:6, 1].pow(2))).sum(1)
        # balance: the centre of mass near the segment between the two legs' support centres
        cs = []
        for name in ("leg_l", "leg_r"):
            lv = g[:, sl[name]]
            ly = lv[..., 1]
            w = torch.exp(-torch.relu(ly) / 0.01) * (ly < 0.04)
            cs.append((w[..., None] * lv).sum(1) / w.sum(1, keepdim=True).clamp_min(1e-6))
        c0, c1 = cs[0][:, [0, 2]], cs[1][:, [0, 2]]
        cxz = com[:, [0, 2]]
        seg = c1 - c0
        tpar = (((cxz - c0) * seg).sum(1) / (seg * seg).sum(1).clamp_min(1e-9)).clamp(0, 1)
        off = (cxz - c0 - tpar[:, None] * seg).norm(dim=1)
        L["balance"] = torch.relu(off - 0.015).pow(2)
        # limits
        L["limits"] = (torch.relu(self.lo - bp).pow(2) + torch.relu(bp - self.hi).pow(2)).sum((1, 2))
        # gaze
        gz = mk[:, 1] - mk[:, 0]
        gz = gz / gz.norm(dim=1, keepdim=True).clamp_min(1e-9)
        to = self.target - mk[:, 1]
        to = to / to.norm(dim=1, keepdim=True).clamp_min(1e-9)
        L["gaze"] = 1.0 - (gz * to).sum(1)
        # collisions: arm points against torso, thigh and head capsules; each leg against the other thigh
        a, b = torso_capsules(T)
        head_c = T[:, 15] + 0.08 * R[:, 15, :, 1]
        a = torch.cat([a, T[:, [1, 2]], head_c[:, None]], 1)
        b = torch.cat([b, T[:, [4, 5]], head_c[:, None] + 1e-4], 1)
        r = torch.cat([self.torso_r, self.thigh_r, self.head_r], 1)
        arms = g[:, sl["arm_l"].start:sl["arm_r"].stop]
        coll = _capsule_penalty(arms, a, b, r)
        leg_r = self.thigh_r[:, :1].expand(-1, 2) * torch.tensor([0.9, 0.6])
        coll = coll + _capsule_penalty(g[:, sl["leg_l"]], T[:, [2, 5]], T[:, [5, 8]], leg_r)
        coll = coll + _capsule_penalty(g[:, sl["leg_r"]], T[:, [1, 4]], T[:, [4, 7]], leg_r)
        L["collision"] = coll
        L["prior"] = (self.prior_w * (bp - self.start[:, 1:]).pow(2)).sum((1, 2))
        L["rest_arm"] = (bp[:, self.rest_arm] - self.start[:, 1:][:, self.rest_arm]).pow(2).sum((1, 2))
        ua = T[:, L_ELBOW] - T[:, L_SHOULDER]
        ua = ua / ua.norm(dim=1, keepdim=True).clamp_min(1e-9)
        L["rest_dir"] = (ua - self.rest_dir).pow(2).sum(1)
        reach = (T[:, R_SHOULDER] - wrist).norm(dim=1) / self.arm_len
        L["extension"] = (reach - self.ext).pow(2)
        L["stance"] = (torch.relu((T[:, 7] - T[:, 8])[:, [0, 2]].norm(dim=1) - 0.5).pow(2)
                       + torch.relu(0.12 - (T[:, 7, 0] - T[:, 8, 0])).pow(2)
                       + torch.relu(0.12 - (T[:, 4, 0] - T[:, 5, 0])).pow(2))  # feet and knees stay apart
        L["smooth"] = bp.pow(2).sum((1, 2))
        anneal = 1.0 - 0.8 * it_frac
        weights = {"wrist": 10000.0, "dir": 600.0, "facing": 2000.0, "below": 3000.0, "feet": 3000.0, "kneel": 1500.0,
                   "flat": 800.0 * anneal, "balance": 10000.0, "limits": 1000.0, "gaze": 2.0, "collision": 3000.0,
                   "prior": 0.5 * anneal, "smooth": 0.02,
                   "rest_arm": 10.0, "extension": 100.0, "stance": 1000.0, "rest_dir": 30.0}
        total = sum(weights[k] * L[k] for k in L)
        return total, L, (R, T, v, com)

    def initial(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Start parameters: the style pose, translated so the wrist is over the target and the feet on the floor."""
        go = self.start[:, 0].clone()
        bp = self.start[:, 1:].clone()
        tr = torch.zeros_like(go)
        with torch.no_grad():
            _, T, v, _ = self.body.forward(go, bp, tr)
            tr[:, 0] = -T[:, R_WRIST, 0]
            tr[:, 2] = -T[:, R_WRIST, 2]
            tr[:, 1] = -v[..., 1].min(1).values
        return go, bp, tr

    def refresh_com(self, go: torch.Tensor, bp: torch.Tensor, tr: torch.Tensor) -> None:
        """Set the centre-of-mass correction to (volume centroid of the full smplx mesh) - (lumped estimate)."""
        body = self.body
        body.com_offset.zero_()
        with torch.no_grad():
            _, _, sub, lumped = body.forward(go, bp, tr)
        n = len(go)
        fp = np.zeros((n, 165))
        fp[:, :3] = go.numpy()
        fp[:, 3:66] = bp.numpy().reshape(n, 63)
        fp[:, 75:] = self.b.hand_pose
        for g, gname in enumerate(GENDERS):
            idx = np.nonzero(self.b.gender == g)[0]
            if len(idx):
                verts, _ = pose_smplx(gname, fp[idx], tr.numpy()[idx], self.b.betas[idx])
                exact = volume_centroid(verts, body_kit(gname).faces)
                body.com_offset[idx] = torch.as_tensor(exact, dtype=body.com_offset.dtype) - lumped[idx]
                low = torch.as_tensor(verts[..., 1].min(1), dtype=sub.dtype)
                self.floor_offset[idx, 1] = low - sub[idx, :, 1].min(1).values  # <= 0: the subset misses it

    def solve(self, iterations: int | None = None, callback: Callable | None = None) -> tuple:
        """Adam from :meth:`initial` → (global orient, body pose, transl, total [N], terms), all detached."""
        iterations = iterations or self.cfg.iterations
        go, bp, tr = (x.clone().requires_grad_(True) for x in self.initial())
        opt = torch.optim.Adam([go, bp, tr], lr=self.cfg.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iterations, eta_min=self.cfg.lr * 0.05)
        refresh = {int(iterations * f) for f in self.cfg.com_refresh}
        for it in range(iterations):
            if it in refresh:
                self.refresh_com(go.detach(), bp.detach(), tr.detach())
            opt.zero_grad(set_to_none=True)
            total, _, _ = self.losses(go, bp, tr, it / max(1, iterations - 1))
            total.sum().backward()
            opt.step()
            sched.step()
            if callback is not None:
                callback(it)
        with torch.no_grad():
            total, L, _ = self.losses(go, bp, tr, 1.0)
        return go.detach(), bp.detach(), tr.detach(), total, L
