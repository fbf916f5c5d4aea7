"""The residual MLP block shared by CGrasp, GrabNet's RefineNet and CReach (same layout in all released code).

Hidden width is always ``n_neurons`` = 256 (every caller passes only Fin and Fout). Skip path: LeakyReLU(fc3(x)) when
Fin != Fout, else x. Main path: bn2(fc2(LeakyReLU(bn1(fc1(x))))). Output: skip + main, then LeakyReLU when
``final_nl`` (every caller uses it). Slope 0.2 throughout. Registration order fc1, bn1, fc2, bn2, fc3 matches the
checkpoints' key order.
"""

from __future__ import annotations

import torch
from torch import nn


class ResBlock(nn.Module):
    """Residual block: fc1(Fin→256), BN, LeakyReLU, fc2(256→Fout), BN, plus a (projected) skip."""

    def __init__(self, fin: int, fout: int, n_neurons: int = 256) -> None:
        super().__init__()
        self.fin, self.fout = fin, fout
        self.fc1 = nn.Linear(fin, n_neurons)
        self.bn1 = nn.BatchNorm1d(n_neurons)
        self.fc2 = nn.Linear(n_neurons, fout)
        self.bn2 = nn.BatchNorm1d(fout)
        if fin != fout:
            self.fc3 = nn.Linear(fin, fout)
        self.ll = nn.LeakyReLU(negative_slope=0.2)

    def forward(self, x: torch.Tensor, final_nl: bool = True) -> torch.Tensor:
        return self.finish(self.fc1(x), self.fc3(x) if self.fin != self.fout else x, final_nl)

    def finish(self, fc1_x: torch.Tensor, skip_x: torch.Tensor, final_nl: bool = True) -> torch.Tensor:
        """The block from fc1(x) and fc3(x) (x itself when Fin = Fout), for callers that form those products in
        parts."""
        skip = self.ll(skip_x) if self.fin != self.fout else skip_x
        h = self.bn2(self.fc2(self.ll(self.bn1(fc1_x))))
        out = skip + h
        return self.ll(out) if final_nl else out
