"""CGrasp: a cVAE that generates a right-hand MANO grasp for a BPS-encoded object and a requested hand direction.

Layout identical to the released ``cgrasp.pt`` key for key and shape for shape (89 keys, 14,635,012 trainable
parameters; research notes §1.2):

* encoder: X = [bps 4096, 99x3 interaction field flattened vertex-major] → enc_bn1 → X0; H = enc_rb1(X0);
  H = enc_rb2([X0, H]); q(z) = Normal(enc_mu(H), softplus(enc_var(H))) — the second head is a *std*.
* decoder: O = dec_bn1([bps, dir]) (the direction is batch-normalised with the BPS); X0 = [z, O];
  H = dec_rb1(X0); H = dec_rb2([X0, H]); heads dec_pose (16x6D, CGrasp column convention), dec_trans (3),
  dec_features (99x3).
* ``enc_bn0`` and the dropout ``do`` exist in the checkpoint/module but are unused, exactly as released.

The direction input is CGrasp's ``d = normalize(v220 - v216)`` in the bbox-centred, rotated object frame; it is the
negation of the API's approach direction (DESIGN §3). Pass unit vectors: the network does not renormalise.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from service.core import rotations
from service.core.nets.checkpoints import LoadReport, load_strict
from service.core.nets.resblock import ResBlock

N_BPS = 4096
N_FEATURE_VERTS = 99
N_HAND_JOINTS = 16  # MANO: root + 15 finger joints

# CGrasp:cgrasp/train/trainer.py rh_ids_sampled — the 99 MANO vertices of the interaction field (research §3.2).
INTERACTION_VERTEX_IDS = (
    1, 4, 8, 13, 22, 24, 35, 45, 47, 63, 79, 82, 85, 89, 90, 97, 102, 104, 122, 144, 156, 158, 161, 171, 173, 177,
    179, 182, 185, 188, 190, 212, 216, 220, 223, 231, 246, 248, 256, 264, 267, 268, 275, 283, 298, 300, 314, 333,
    342, 346, 350, 357, 361, 367, 379, 381, 388, 393, 407, 426, 431, 444, 448, 453, 462, 470, 489, 491, 495, 498,
    500, 508, 516, 537, 546, 555, 559, 564, 573, 589, 607, 609, 613, 618, 625, 658, 669, 672, 676, 690, 706, 710,
    712, 724, 733, 744, 749, 755, 763,
)


@dataclass
class HandParams:
    """Decoded MANO parameters (axis-angle, flat_hand_mean=True, right hand) plus the 16 joint rotations."""

    global_orient: torch.Tensor  # [B, 3]
    hand_pose: torch.Tensor  # [B, 45]
    transl: torch.Tensor  # [B, 3]
    rotmats: torch.Tensor  # [B, 16, 3, 3]; index 0 = root


def decode_hand_6d(pose6d: torch.Tensor, transl: torch.Tensor) -> HandParams:
    """CGrasp/RefineNet ``parms_decode``: [B, 96] column-convention 6D + [B, 3] → MANO axis-angle parameters."""
    b = pose6d.shape[0]
    rotmats = rotations.cgrasp_6d_to_matrix(pose6d.reshape(b, N_HAND_JOINTS, 6))
    aa = rotations.matrix_to_axis_angle(rotmats).reshape(b, N_HAND_JOINTS * 3)
    return HandParams(global_orient=aa[:, :3], hand_pose=aa[:, 3:], transl=transl, rotmats=rotmats)


def interaction_field(hand_vertices: torch.Tensor, object_points: torch.Tensor,
                      vertex_ids: Sequence[int] = INTERACTION_VERTEX_IDS) -> torch.Tensor:
    """The encoder's 99x3 field: for each interaction vertex, hand vertex − its nearest object point; [B,99,3].

    ``vertex_ids``: the hand asset's 99 interaction vertices (the licensed MANO's by default; the stand-in hand's
    are in its annotations, ``mano.interaction_vertices``)."""
    v = hand_vertices[:, list(vertex_ids)]
    nearest = torch.cdist(v, object_points).argmin(-1)
    picked = torch.gather(object_points, 1, nearest[..., None].expand(-1, -1, 3))
    return v - picked


def direction_condition(approach_direction: torch.Tensor, side: str = "right") -> torch.Tensor:
    """CGrasp's ``dir_hand`` for an API approach direction [B, 3] (object → where the hand comes from, in the
    frame of the prepared object points): its negation (CWGrasp passes −ray), x-mirrored for a left hand."""
    if side not in ("right", "left"):
        raise ValueError("side must be 'right' or 'left'")
    d = -approach_direction / approach_direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    if side == "left":
        d = d * torch.tensor([-1.0, 1.0, 1.0], dtype=d.dtype, device=d.device)
    return d


class CGrasp(nn.Module):
    """The CGrasp cVAE with the released layout; ``encode``/``decode``/``forward``/``sample`` as in the paper."""

    def __init__(self, n_neurons: int = 512, latent_dim: int = 16, in_bps: int = N_BPS) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        in_features = N_FEATURE_VERTS * 3
        in_dir = 3
        enc_in = in_bps + in_features
        dec_in = in_bps + in_dir
        # Registration order = the checkpoint's key order.
        self.enc_bn0 = nn.BatchNorm1d(in_bps)  # present in the released file, unused
        self.enc_bn1 = nn.BatchNorm1d(enc_in)
        self.enc_rb1 = ResBlock(enc_in, n_neurons)
        self.enc_rb2 = ResBlock(enc_in + n_neurons, n_neurons)
        self.enc_mu = nn.Linear(n_neurons, latent_dim)
        self.enc_var = nn.Linear(n_neurons, latent_dim)
        self.do = nn.Dropout(p=0.1)  # unused, as released
        self.dec_bn1 = nn.BatchNorm1d(dec_in)
        self.dec_rb1 = ResBlock(latent_dim + dec_in, n_neurons)
        self.dec_rb2 = ResBlock(latent_dim + dec_in + n_neurons, n_neurons)
        self.dec_pose = nn.Linear(n_neurons, N_HAND_JOINTS * 6)
        self.dec_trans = nn.Linear(n_neurons, 3)
        self.dec_features = nn.Linear(n_neurons, in_features)

    def encode(self, bps_object: torch.Tensor, verts2obj: torch.Tensor) -> torch.distributions.Normal:
        """q(z | object, field): bps [B, 4096], field [B, 99, 3] (or [B, 297]) → Normal over [B, latent]."""
        x = torch.cat([bps_object, verts2obj.reshape(verts2obj.shape[0], -1)], dim=1)
        x0 = self.enc_bn1(x)
        h = self.enc_rb1(x0)
        h = self.enc_rb2(torch.cat([x0, h], dim=1))
        return torch.distributions.Normal(self.enc_mu(h), F.softplus(self.enc_var(h)))

    def decode(self, z: torch.Tensor, bps_object: torch.Tensor, dir_hand: torch.Tensor) -> dict[str, torch.Tensor]:
        """z [B, latent], bps [B, 4096], direction [B, 3] → MANO parameters, raw 6D, field and z."""
        o = self.dec_bn1(torch.cat([bps_object, dir_hand], dim=1))
        x0 = torch.cat([z, o], dim=1)
        h = self.dec_rb1(x0)
        h = self.dec_rb2(torch.cat([x0, h], dim=1))
        return self._heads(h, z)

    def _heads(self, h: torch.Tensor, z: torch.Tensor) -> dict[str, torch.Tensor]:
        """The decoder's output heads on its last hidden layer h [B, 512]."""
        pose6d = self.dec_pose(h)
        transl = self.dec_trans(h)
        hand = decode_hand_6d(pose6d, transl)
        return {
            "global_orient": hand.global_orient, "hand_pose": hand.hand_pose, "transl": hand.transl,
            "rotmats": hand.rotmats, "pose6d": pose6d, "dist": self.dec_features(h), "z": z,
        }

    @torch.no_grad()
    def object_terms(self, bps_object: torch.Tensor) -> dict[str, torch.Tensor]:
        """The decoder's first-layer products with one object's BPS [4096] (eval mode, biases included): the same
        for every latent and direction, so a service computes them once per object (:meth:`sample`'s ``terms``).
        They are most of the decoder's weights (the BPS columns of both residual blocks' input layers)."""
        n_bps, lat = bps_object.shape[-1], self.latent_dim
        bn = self.dec_bn1
        scale = bn.weight[:n_bps] / torch.sqrt(bn.running_var[:n_bps] + bn.eps)
        o_bps = (bps_object.reshape(1, n_bps) - bn.running_mean[:n_bps]) * scale + bn.bias[:n_bps]
        cols = slice(lat, lat + n_bps)
        return {f"{name}.{fc}": F.linear(o_bps, getattr(rb, fc).weight[:, cols], getattr(rb, fc).bias)
                for name, rb in (("rb1", self.dec_rb1), ("rb2", self.dec_rb2)) for fc in ("fc1", "fc3")}

    def decode_with_terms(self, z: torch.Tensor, terms: dict[str, torch.Tensor],
                          dir_hand: torch.Tensor) -> dict[str, torch.Tensor]:
        """:meth:`decode` for one object whose :meth:`object_terms` are given (eval mode; the same outputs to float
        round-off)."""
        n_bps, lat = self.dec_bn1.num_features - dir_hand.shape[1], self.latent_dim
        bn = self.dec_bn1
        d = slice(n_bps, None)
        o_dir = (dir_hand - bn.running_mean[d]) * (bn.weight[d] / torch.sqrt(bn.running_var[d] + bn.eps)) + bn.bias[d]

        def first(rb: ResBlock, name: str, tail: torch.Tensor) -> torch.Tensor:
            # x = [z | BPS | tail]: the BPS columns' product is the object's term
            parts = []
            for fc in ("fc1", "fc3"):
                w = getattr(rb, fc).weight
                parts.append(F.linear(z, w[:, :lat]) + F.linear(tail, w[:, lat + n_bps:]) + terms[f"{name}.{fc}"])
            return rb.finish(*parts)

        h = first(self.dec_rb1, "rb1", o_dir)
        h = first(self.dec_rb2, "rb2", torch.cat([o_dir, h], dim=1))
        return self._heads(h, z)

    def forward(self, bps_object: torch.Tensor, verts2obj: torch.Tensor,
                dir_hand: torch.Tensor) -> dict[str, torch.Tensor]:
        """Training pass: encode, reparameterised sample, decode; adds ``mean`` and ``std`` of q(z)."""
        q = self.encode(bps_object, verts2obj)
        out = self.decode(q.rsample(), bps_object, dir_hand)
        out.update(mean=q.mean, std=q.scale)
        return out

    @torch.no_grad()
    def sample(self, bps_object: torch.Tensor, dir_hand: torch.Tensor,
               generator: torch.Generator | None = None,
               terms: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """Inference: z ~ N(0, I) from ``generator`` (seeded by the caller) and decode in eval mode; with ``terms``
        (:meth:`object_terms` of the one object every row of ``bps_object`` shows) without the BPS products."""
        was_training = self.training
        self.eval()
        z = torch.randn(bps_object.shape[0], self.latent_dim, generator=generator, dtype=bps_object.dtype)
        try:
            if terms is not None:
                return self.decode_with_terms(z.to(dir_hand.device), terms, dir_hand)
            return self.decode(z.to(bps_object.device), bps_object, dir_hand)
        finally:
            self.train(was_training)


def load_cgrasp(source: str | Path | Mapping[str, torch.Tensor], *,
                module: CGrasp | None = None) -> tuple[CGrasp, LoadReport]:
    """Build a CGrasp and load ``source`` (a path to ours or the official ``cgrasp.pt``, or a state_dict) strictly."""
    net = module if module is not None else CGrasp()
    report = load_strict(net, source)
    net.eval()
    return net, report
