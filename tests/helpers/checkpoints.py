"""Randomly initialised network checkpoints: the plumbing of the grasp pipeline without the trained weights."""

from __future__ import annotations

from pathlib import Path

import torch

from service.core.nets.cgrasp import CGrasp
from service.core.nets.checkpoints import save_checkpoint
from service.core.nets.creach import CReach
from service.core.nets.refinenet import RefineNet


def random_checkpoints(directory: Path, n_hand_verts: int = 1629) -> Path:
    """Randomly initialised cgrasp / cgrasp_baseline / refinenet / creach checkpoints in ``directory``: the plumbing
    is the same as trained."""
    torch.manual_seed(0)
    save_checkpoint(CGrasp(), directory / "cgrasp.pt")
    save_checkpoint(CGrasp(), directory / "cgrasp_baseline.pt")
    rn = RefineNet(n_hand_verts=n_hand_verts)
    with torch.no_grad():  # keep random corrections small so the hands stay near the object
        rn.out_p.weight.mul_(0.01)
        rn.out_t.weight.mul_(0.01)
    save_checkpoint(rn, directory / "refinenet.pt")
    save_checkpoint(CReach(), directory / "creach.pt")
    return directory
