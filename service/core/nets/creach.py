"""CReach: a cVAE that generates a SMPL-X body whose wrist reaches a target with a requested arm direction.

Layout identical to the released ``creach.pt`` (research notes CReach §1.1–1.2; 1,265,985 trainable parameters):
encoder BN(347) → rb1(347→256) → dropout → rb2([x0, h] 603→256) → rb3(256→256) → mu, std = softplus + 1e-10;
decoder BN(23) → rb1(23→256) → dropout → rb2([x0, h] 279→256) → dropout → rb3 → dec_trans (3), dec_pose (55x6D).

Everything lives in CReach's canonical frame: y-up, floor at y = 0, body facing +z; translations are relative to
the reaching wrist. The 6D code is the **row** convention (first two rows of each rotation, pytorch3d), unlike
CGrasp. Conditions, in order: wrist height (1), arm direction wrist→elbow (3), betas (10), then z (8), then the
grasp-type flag (0 right, 1 left) — z sits between betas and the flag.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from service.core import rotations
from service.core.bodies.joints import ELBOW, WRIST
from service.core.bodies.layout import split_full_pose
from service.core.nets.checkpoints import LoadReport, load_strict
from service.core.nets.resblock import ResBlock

N_JOINTS = 55
N_BETAS = 10
LATENT_DIM = 8
ENC_IN = N_JOINTS * 6 + 3 + 1 + 3 + N_BETAS  # 347
DEC_COND = 1 + 3 + N_BETAS + 1  # 15

# SMPL-X joint indices used for the conditions (research notes CReach §1.3).
GRASP_TYPE = {"right": 0.0, "left": 1.0}



def arm_direction(joints: torch.Tensor, side: str) -> torch.Tensor:
    """Unit wrist→elbow vector from SMPL-X joints [B, ≥55, 3] for ``side`` 'right'|'left' → [B, 3]."""
    d = joints[:, ELBOW[side]] - joints[:, WRIST[side]]
    return d / (d.norm(dim=-1, keepdim=True) + 1e-8)


def encoder_input(fullpose_rotmat: torch.Tensor, transl_rel: torch.Tensor, wrist_height: torch.Tensor,
                  direction: torch.Tensor, betas: torch.Tensor) -> torch.Tensor:
    """Concatenate the 347 encoder inputs in the released order: pose 6D (rows) 330, transl − wrist 3, height 1,
    direction 3, betas 10."""
    b = fullpose_rotmat.shape[0]
    pose6d = rotations.matrix_to_creach_6d(fullpose_rotmat.reshape(b, N_JOINTS, 3, 3)).reshape(b, -1)
    return torch.cat([pose6d, transl_rel, wrist_height.reshape(b, 1), direction, betas], dim=1)


def decoder_input(wrist_height: torch.Tensor, direction: torch.Tensor, betas: torch.Tensor, z: torch.Tensor,
                  grasp_type: torch.Tensor) -> torch.Tensor:
    """Concatenate the 23 decoder inputs in the released order: height 1, direction 3, betas 10, z 8, flag 1."""
    b = z.shape[0]
    return torch.cat([wrist_height.reshape(b, 1), direction, betas, z, grasp_type.reshape(b, 1).to(z.dtype)], dim=1)


def split_fullpose(rotmats: torch.Tensor) -> dict[str, torch.Tensor]:
    """[B, 55, 3, 3] rotations → SMPL-X axis-angle parameters (global_orient [B,3], body_pose [B,63], ...)."""
    return split_full_pose(rotations.matrix_to_axis_angle(rotmats))


class CReach(nn.Module):
    """The CReach cVAE with the released layout."""

    def __init__(self, n_neurons: int = 256, enc_in: int = ENC_IN, dec_in: int = DEC_COND,
                 latent_dim: int = LATENT_DIM) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        self.enc_bn1 = nn.BatchNorm1d(enc_in)
        self.enc_rb1 = ResBlock(enc_in, n_neurons)
        self.enc_rb2 = ResBlock(enc_in + n_neurons, n_neurons)
        self.enc_rb3 = ResBlock(n_neurons, n_neurons)
        self.enc_mu = nn.Linear(n_neurons, latent_dim)
        self.enc_var = nn.Linear(n_neurons, latent_dim)
        self.dec_bn1 = nn.BatchNorm1d(dec_in + latent_dim)
        self.dec_rb1 = ResBlock(dec_in + latent_dim, n_neurons)
        self.dec_rb2 = ResBlock(dec_in + latent_dim + n_neurons, n_neurons)
        self.dec_rb3 = ResBlock(n_neurons, n_neurons)
        self.dec_trans = nn.Linear(n_neurons, 3)
        self.dec_pose = nn.Linear(n_neurons, N_JOINTS * 6)
        self.dout = nn.Dropout(p=0.3)

    def encode(self, x: torch.Tensor) -> torch.distributions.Normal:
        """q(z | body, conditions) from the 347-d encoder input (see :func:`encoder_input`)."""
        x0 = self.enc_bn1(x)
        h = self.dout(self.enc_rb1(x0))
        h = self.enc_rb2(torch.cat([x0, h], dim=1))
        h = self.enc_rb3(h)
        return torch.distributions.Normal(self.enc_mu(h), F.softplus(self.enc_var(h)) + 1e-10)

    def decode(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """23-d decoder input (see :func:`decoder_input`) → pose (raw 6D [B,330] and rotations [B,55,3,3]) and
        transl relative to the wrist [B,3]."""
        x0 = self.dec_bn1(x)
        h = self.dout(self.dec_rb1(x0))
        h = self.dout(self.dec_rb2(torch.cat([x0, h], dim=1)))
        h = self.dec_rb3(h)
        pose = self.dec_pose(h)
        rotmats = rotations.creach_6d_to_matrix(pose.reshape(-1, N_JOINTS, 6))
        return {"pose": pose, "trans": self.dec_trans(h), "rotmats": rotmats}

    def forward(self, enc_x: torch.Tensor, conditions: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Training pass: encode, reparameterised z, decode with ``conditions`` (wrist_height, direction, betas,
        grasp_type); adds ``mean``/``std``."""
        q = self.encode(enc_x)
        z = q.rsample()
        out = self.decode(decoder_input(conditions["wrist_height"], conditions["direction"], conditions["betas"], z,
                                        conditions["grasp_type"]))
        out.update(mean=q.mean, std=q.scale, z=z)
        return out

    @torch.no_grad()
    def sample(self, wrist_height: torch.Tensor, direction: torch.Tensor, betas: torch.Tensor, grasp_type: torch.Tensor,
               generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Inference in eval mode with z ~ N(0, I) drawn from ``generator``."""
        was_training = self.training
        if was_training:  # a served network is in eval mode already: skip walking the module tree twice
            self.eval()
        z = torch.randn(direction.shape[0], self.latent_dim, generator=generator, dtype=direction.dtype)
        try:
            out = self.decode(decoder_input(wrist_height, direction, betas, z.to(direction.device), grasp_type))
        finally:
            if was_training:
                self.train()
        out["z"] = z
        return out


def load_creach(source: str | Path | Mapping[str, torch.Tensor], *,
                module: CReach | None = None) -> tuple[CReach, LoadReport]:
    """Build a CReach and load ours or the official ``creach.pt`` strictly."""
    net = module if module is not None else CReach()
    report = load_strict(net, source)
    net.eval()
    return net, report
