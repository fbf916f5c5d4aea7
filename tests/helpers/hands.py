"""Hand models for kernel tests."""

from __future__ import annotations


def lean_hand(model, *, correctives: bool = False, seed: int = 0):
    """A MANO model (a copy given random pose correctives if asked: the stand-in has none) and its lean forward."""
    import copy

    import torch

    from service.core.bodies.lean_mano import SkinnedHand

    model = copy.deepcopy(model)
    if correctives:
        model.posedirs = 0.01 * torch.randn(model.posedirs.shape, generator=torch.Generator().manual_seed(seed))
    return model, SkinnedHand(model)
