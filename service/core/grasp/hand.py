"""The MANO hand as the grasp stage uses it: both sides of one asset set, the palm pair, the palmar vertices, the
rest wrist joints and the lean forward the refinement and the polish pose it with."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from service.core.bodies.lean_mano import SkinnedHand
from service.core.bodies.palm import OFFICIAL_PALM_PAIR, palm_direction, palmar_vertices

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle


@dataclass
class HandSpec:
    """The right and left MANO models of one asset set and what the generator derives from them."""

    right: torch.nn.Module
    left: torch.nn.Module
    right_id: str
    left_id: str
    faces: dict[str, np.ndarray]  # per side, closed with the wrist cap when the asset has one
    palm_pair: tuple[int, int]  # d = unit(v[b] − v[a]), out of the palm
    inner: np.ndarray  # [V] bool, palmar-side vertices (polish attraction)
    j0: dict[str, np.ndarray]  # rest root joint per side (zero betas)
    skinned: SkinnedHand | None = None  # lean forward of the right model (network frame: refine, polish)

    @property
    def n_vertices(self) -> int:
        return len(self.inner)

    def palm_direction(self, vertices: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """Unit palm directions of this asset's hands [..., V, 3] → [..., 3]."""
        return palm_direction(vertices, self.palm_pair)


def hand_spec(bundle: ModelBundle, provenance: str = "standin") -> HandSpec:
    """The :class:`HandSpec` of the ``provenance`` MANO assets (``standin`` or ``official``), built once per bundle."""

    def build() -> HandSpec:
        rid, lid = f"{provenance}-mano-right", f"{provenance}-mano-left"
        right, left = bundle.bodies.get(rid), bundle.bodies.get(lid)
        try:
            ann = bundle.bodies.annotations(rid)["mano"]
            pair = tuple(int(i) for i in ann["palm_direction_vertices"])
            cap = np.asarray(ann.get("wrist_cap_faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
        except Exception:  # official assets carry no annotations: CGrasp's own constants
            pair, cap = OFFICIAL_PALM_PAIR, np.zeros((0, 3), dtype=np.int64)
        with torch.no_grad():
            rr = right(betas=torch.zeros(1, 10))
            rl = left(betas=torch.zeros(1, 10))
        rest_v = rr.vertices[0].double().numpy()
        joints = rr.joints[0, :16].double().numpy()
        faces_r = np.vstack([right.faces, cap]) if len(cap) else right.faces
        faces_l = np.asarray(left.faces, dtype=np.int64)
        if len(cap):
            faces_l = np.vstack([faces_l, cap[:, [0, 2, 1]]])
        lbs = right.model.lbs_weights.detach().double().numpy()
        return HandSpec(right=right, left=left, right_id=rid, left_id=lid, faces={"right": faces_r, "left": faces_l},
                        palm_pair=pair, inner=palmar_vertices(rest_v, right.faces, joints, lbs, pair),
                        j0={"right": joints[0], "left": rl.joints[0, 0].double().numpy()},
                        skinned=SkinnedHand(right.model))

    return bundle.derived.get(f"hand-spec:{provenance}", build)
