"""Balance in the optimisation: the signed distance of the centre of mass's floor projection to the base of support
(the vertices on the floor), differentiable, so that a body can be pulled over its feet, and the trunk's lean; the
centre of mass is the mass-weighted mean of the posed vertex subset the losses already read
(:func:`~service.core.bodies.mass.vertex_masses`). The exact figures are :mod:`service.core.plausibility`'s, on the
full mesh."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError

from service.core.wholebody.index_sets import BodyIndexSets

SUPPORT_NEAR_M = 0.02  # the base of support: the sole and simplified vertices this close to the floor
BALANCE_MARGIN_M = 0.04  # the centre of mass is pulled this far inside the base of support
LEG_ON_FLOOR_M = 0.01  # each leg's lowest vertex is held this close to the floor (above or below it)
LEAN_FREE_RAD = float(np.radians(28.0))  # trunk lean past this costs ...
LEAN_LOW_M = 0.6  # ... for objects this high or higher; lower ones allow more lean, ...
LEAN_FREE_PER_M = float(np.radians(90.0))  # ... this much more per metre below that height
HEAD_CLEARANCE_M = 0.03  # the head's vertices are kept this far outside the receptacle's convex hull


def support_margin(com: torch.Tensor, points: torch.Tensor, near_m: float) -> torch.Tensor:
    """Signed distance [N] (m) of each centre of mass's floor projection com [N, 3] to the convex hull of the points
    [N, P, 3] within ``near_m`` of the floor (above or below it), positive inside, differentiable in both: the least
    signed distance to the hull's edges (the hull is found on the detached points); with fewer than three such
    points, minus the distance to the nearest; with none, minus the distance to the lowest point."""
    out = []
    q_all, p_all = com[:, :2], points[..., :2]
    for i in range(len(com)):
        z = points[i, :, 2].detach()
        sel = torch.nonzero(z.abs() <= near_m).reshape(-1)
        if len(sel) == 0:
            sel = z.argmin().reshape(1)
        p, q = p_all[i, sel], q_all[i]
        order = None
        if len(sel) >= 3:
            try:
                order = torch.as_tensor(ConvexHull(p.detach().double().numpy()).vertices)  # counter-clockwise
            except QhullError:
                order = None
        if order is None:
            out.append(-(p - q).norm(dim=-1).min())
            continue
        a = p[order]
        e = torch.roll(a, -1, 0) - a
        w = q - a
        cross = e[:, 0] * w[:, 1] - e[:, 1] * w[:, 0]  # > 0: q on the inner side of the edge
        out.append((cross / e.norm(dim=-1).clamp_min(1e-9)).min())
    return torch.stack(out)


def lean_angle(joints: torch.Tensor, pelvis: int = 0, neck: int = 12) -> torch.Tensor:
    """Angle (rad) [N] between the pelvis→neck vector of joints [N, J, 3] and the vertical."""
    d = joints[:, neck] - joints[:, pelvis]
    return torch.arccos((d[:, 2] / d.norm(dim=-1).clamp_min(1e-9)).clamp(-1 + 1e-6, 1 - 1e-6))


class StandingTerms:
    """Stage 1's standing terms of a batch (per sample [N], from the Poser's output): the centre of mass inside the
    base of support (``balance``), each leg on the floor, neither above nor in it (``legs``), the trunk not folded
    past ``LEAN_FREE_RAD`` (more for low objects; ``lean``) and the head out of the receptacle's convex hull
    (``head``, with ``receptacle_planes`` [F, 4])."""

    def __init__(self, sets: BodyIndexSets, object_height: torch.Tensor, receptacle_planes: np.ndarray | None,
                 dtype: torch.dtype) -> None:
        self.mass = torch.as_tensor(sets.mass, dtype=dtype)
        self.legs = [torch.as_tensor(np.flatnonzero(sets.support_leg == k)) for k in (0, 1)]
        self.head = torch.as_tensor(sets.head)
        self.planes = None if receptacle_planes is None else torch.as_tensor(receptacle_planes, dtype=dtype)
        self.lean_free = LEAN_FREE_RAD + LEAN_FREE_PER_M * torch.relu(LEAN_LOW_M - object_height)

    def __call__(self, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        com = (self.mass[None, :, None] * out["simplified"]).sum(1)
        margin = support_margin(com, out["support"], SUPPORT_NEAR_M)
        low = [out["support"][:, ids, 2].min(1).values for ids in self.legs]
        terms = {"balance": torch.relu(BALANCE_MARGIN_M - margin) ** 2,
                 "legs": sum(torch.relu(z.abs() - LEG_ON_FLOOR_M) ** 2 for z in low),
                 "lean": torch.relu(lean_angle(out["joints"]) - self.lean_free) ** 2}
        if self.planes is not None:
            head = out["simplified"][:, self.head]
            outside = (head @ self.planes[:, :3].T + self.planes[:, 3]).max(-1).values  # < 0 inside the hull
            terms["head"] = (torch.relu(HEAD_CLEARANCE_M - outside) ** 2).mean(1)
        return terms
