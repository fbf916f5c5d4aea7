"""Poses a batch of bodies for the losses: the full SMPL-X model or the subset skinning of the vertices they read."""

from __future__ import annotations

import numpy as np
import torch

from service.core.bodies.models import SmplxBody
from service.core.bodies.subset import SubsetSmplx
from service.core.wholebody.index_sets import BodyIndexSets


class Poser:
    """Poses the batch with the full smplx model (paper) or the subset skinning (fast); returns named vertex sets."""

    def __init__(self, body: SmplxBody, sets: BodyIndexSets, betas: np.ndarray, expression: np.ndarray,
                 subset: bool) -> None:
        self.body, self.subset = body, subset
        n = len(betas)
        self.betas = torch.as_tensor(betas, dtype=body.dtype)
        self.expression = torch.as_tensor(expression, dtype=body.dtype)
        groups = {"simplified": sets.simplified, "hand": sets.hand, "gaze": np.asarray(sets.gaze),
                  "floor": np.concatenate([sets.soles, sets.simplified]),
                  "support": np.concatenate([sets.soles, sets.simplified])}  # floor's vertices in either mode
        if subset:
            idx, inverse = np.unique(np.concatenate(list(groups.values())), return_inverse=True)
            self.model = SubsetSmplx(body, idx, betas=self.betas, expression=self.expression, batch=n)
            pos, start = {}, 0
            for k, g in groups.items():
                pos[k] = torch.as_tensor(inverse[start:start + len(g)])
                start += len(g)
        else:
            pos = {k: torch.as_tensor(g) for k, g in groups.items()}
            pos["floor"] = None  # every vertex
        self.pos = pos
        self.sets = sets
        self.hand_model = (SubsetSmplx(body, sets.hand, betas=self.betas, expression=self.expression, batch=n)
                           if subset else None)

    def hand_subset(self) -> SubsetSmplx:
        """The subset model of the grasping hand's vertices (the fast profile's own; built here for the full model),
        for the stages that pose only the hand."""
        if self.hand_model is None:
            return SubsetSmplx(self.body, self.sets.hand, betas=self.betas, expression=self.expression,
                               batch=len(self.betas))
        return self.hand_model

    def hand(self, p: dict[str, torch.Tensor]) -> torch.Tensor:
        """Only the grasping hand's vertices [N, H, 3] (stage 2 and the contact stage read nothing else)."""
        if self.hand_model is None:
            return self(p)["hand"]
        return self.hand_model(**{k: p[k] for k in p if k not in ("betas", "expression")})[0]

    def __call__(self, p: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if self.subset:
            v, j = self.model(**{k: p[k] for k in p if k not in ("betas", "expression")})
        else:
            out = self.body(**{**p, "betas": self.betas, "expression": self.expression})
            v, j = out.vertices, out.joints[:, :55]
        res = {k: (v if idx is None else v[:, idx]) for k, idx in self.pos.items()}
        res["joints"] = j
        return res
