"""RefineNet (GrabNet's, reused unchanged by CGrasp): iterative correction of a MANO grasp from hand–object distances.

Layout identical to the released ``refinenet.pt`` (57 network keys, 3,261,047 parameters; research notes §1.5).
Each of the 3 iterations: X0 = [bn1(h2o) 778, pose 96 (CGrasp column 6D), transl 3]; H = dout(rb1(X0));
H = dout(rb2([H, X0])); H = dout(rb3([H, X0])) — note [H, X0], the reverse of CGrasp's order — then *additive*
updates pose += out_p(H), transl += out_t(H) in raw 6D space. Before iterations 2 and 3 the hand is re-posed and
h2o recomputed as the **unsigned** distance of each of the 778 hand vertices to the nearest object point.

The reference attaches a MANO layer as ``self.rhm_train``; here the hand model is passed to ``forward`` explicitly
(no hidden state), so the module's state_dict holds the 57 network keys only. Official files written by GrabNet's
trainer may also carry ``rhm_train.*`` tensors; :func:`load_refinenet` drops those and lists them in its report.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import torch
from torch import nn

from service.core import rotations
from service.core.nets.cgrasp import HandParams, decode_hand_6d
from service.core.nets.checkpoints import LoadReport, load_strict, read_state_dict
from service.core.nets.resblock import ResBlock

N_HAND_VERTS = 778

# (global_orient [B,3], hand_pose [B,45], transl [B,3]) axis-angle, flat_hand_mean=True → vertices [B,778,3]
HandModel = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

RHM_PREFIX = "rhm_train."


def hand_to_object_distance(hand_vertices: torch.Tensor, object_points: torch.Tensor) -> torch.Tensor:
    """Unsigned distance of every hand vertex to its nearest object point: [B,778,3], [B,N,3] → [B,778]."""
    return torch.cdist(hand_vertices, object_points).amin(dim=-1)


class RefineNet(nn.Module):
    """GrabNet's RefineNet with the released layout."""

    def __init__(self, n_hand_verts: int = N_HAND_VERTS, h_size: int = 512, n_iters: int = 3) -> None:
        super().__init__()
        self.n_iters = n_iters
        self.n_hand_verts = n_hand_verts
        in_size = n_hand_verts + 16 * 6 + 3  # 877 for the licensed 778-vertex MANO
        self.bn1 = nn.BatchNorm1d(n_hand_verts)
        self.rb1 = ResBlock(in_size, h_size)
        self.rb2 = ResBlock(in_size + h_size, h_size)
        self.rb3 = ResBlock(in_size + h_size, h_size)
        self.out_p = nn.Linear(h_size, 16 * 6)
        self.out_t = nn.Linear(h_size, 3)
        self.dout = nn.Dropout(0.3)
        self.actvf = nn.LeakyReLU(0.2, inplace=True)  # unused, as released
        self.tanh = nn.Tanh()  # unused, as released

    def step(self, h2o_dist: torch.Tensor, pose6d: torch.Tensor, transl: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """One refinement iteration in raw 6D space: returns the updated (pose6d [B,96], transl [B,3])."""
        x0 = torch.cat([self.bn1(h2o_dist), pose6d, transl], dim=1)
        h = self.dout(self.rb1(x0))
        h = self.dout(self.rb2(torch.cat([h, x0], dim=1)))
        h = self.dout(self.rb3(torch.cat([h, x0], dim=1)))
        return pose6d + self.out_p(h), transl + self.out_t(h)

    def forward(self, h2o_dist: torch.Tensor, fpose_rhand_rotmat_f: torch.Tensor, trans_rhand_f: torch.Tensor,
                global_orient_rhand_rotmat_f: torch.Tensor, verts_object: torch.Tensor,
                hand_model: HandModel | None = None, n_iters: int | None = None) -> dict[str, torch.Tensor]:
        """Refine a grasp; the argument names are the reference's (they were passed as kwargs there).

        h2o_dist [B,778] (unsigned), finger rotations [B,15,3,3], transl [B,3], root rotation [B,3,3], object points
        [B,N,3]. ``hand_model`` poses MANO for the h2o recomputation; it is required when more than one iteration runs.
        """
        iters = self.n_iters if n_iters is None else n_iters
        if iters > 1 and hand_model is None:
            raise ValueError("RefineNet needs a hand_model to recompute h2o distances for more than one iteration")
        b = h2o_dist.shape[0]
        rot = torch.cat([global_orient_rhand_rotmat_f.reshape(b, 1, 3, 3), fpose_rhand_rotmat_f.reshape(b, 15, 3, 3)],
                        dim=1)
        pose6d = rotations.matrix_to_cgrasp_6d(rot).reshape(b, 96)
        transl = trans_rhand_f
        h2o = h2o_dist
        for i in range(iters):
            if i > 0:
                hand = decode_hand_6d(pose6d, transl)
                verts = hand_model(hand.global_orient, hand.hand_pose, hand.transl)
                h2o = hand_to_object_distance(verts, verts_object)
            pose6d, transl = self.step(h2o, pose6d, transl)
        hand: HandParams = decode_hand_6d(pose6d, transl)
        return {"global_orient": hand.global_orient, "hand_pose": hand.hand_pose, "transl": hand.transl,
                "rotmats": hand.rotmats, "pose6d": pose6d}


def load_refinenet(source: str | Path | Mapping[str, torch.Tensor], *,
                   module: RefineNet | None = None) -> tuple[RefineNet, LoadReport]:
    """Build a RefineNet and load ours or the official ``refinenet.pt`` strictly (``rhm_train.*`` dropped, listed).

    Without ``module`` the network is sized from the file's ``bn1`` (one input per hand vertex: 778 for the
    licensed MANO, 1629 for the stand-in hand), so a checkpoint only loads for the hand it was trained with."""
    if module is None:
        state, _ = read_state_dict(source)
        n_verts = state["bn1.weight"].shape[0] if "bn1.weight" in state else N_HAND_VERTS
        net = RefineNet(n_hand_verts=int(n_verts))
    else:
        net = module
    report = load_strict(net, source, ignore_prefixes=(RHM_PREFIX,))
    net.eval()
    return net, report
