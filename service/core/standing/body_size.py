"""The size of the body a standing place is for: its height, shoulder height and arm lengths, from SMPL-X betas (the
shaped rest pose of the body model that poses it, read with numpy from its ``.npz``: the ReachingField needs no
torch) or from a height alone (the default shape scaled to it)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from service.core.bodies.joints import ARM_CHAIN
from service.core.cache import once_per

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from service.core.bodies.assets import BodyAsset
    from service.core.bundle import ModelBundle

Source = Literal["default", "betas", "height"]
HEIGHT_RANGE_M = (0.8, 2.5)  # heights a request may ask for
BETAS = 10


@dataclass(frozen=True)
class BodySize:
    """Rest-pose measures of a body, metres (the shoulder's height above the soles)."""

    height_m: float
    shoulder_m: float
    upper_arm_m: float
    forearm_m: float
    source: Source = "default"

    def as_dict(self) -> dict:
        return {"height_m": self.height_m, "shoulder_height_m": self.shoulder_m,
                "arm_length_m": self.upper_arm_m + self.forearm_m, "source": self.source}


@dataclass(frozen=True)
class ShapeBasis:
    """What a SMPL-X model's rest pose (y-up) does with betas: vertex heights [V] and their shape directions [V, 10],
    the joints [J, 3] and theirs [J, 3, 10] (the joint regressor applied to the shaped template)."""

    heights: np.ndarray
    height_dirs: np.ndarray
    joints: np.ndarray
    joint_dirs: np.ndarray

    @classmethod
    def read(cls, path: Path) -> ShapeBasis:
        """From a SMPL-X ``.npz`` (``v_template``, ``shapedirs``, ``J_regressor``)."""
        with np.load(path, allow_pickle=False) as z:
            v = z["v_template"].astype(np.float64)
            dirs = z["shapedirs"][:, :, :BETAS].astype(np.float64)
            reg = np.asarray(z["J_regressor"], dtype=np.float64)
        return cls(heights=v[:, 1], height_dirs=dirs[:, 1], joints=reg @ v,
                   joint_dirs=np.einsum("jv,vcb->jcb", reg, dirs))


def body_size(basis: ShapeBasis, betas: ArrayLike | None = None) -> BodySize:
    """The measures of the body ``basis`` describes, shaped by ``betas`` [10] (None: its default shape)."""
    b = np.zeros(BETAS) if betas is None else np.asarray(betas, dtype=np.float64).reshape(BETAS)
    y = basis.heights + basis.height_dirs @ b
    j = basis.joints + basis.joint_dirs @ b
    _, shoulder, elbow, wrist = ARM_CHAIN["right"]
    return BodySize(height_m=float(y.max() - y.min()), shoulder_m=float(j[shoulder, 1] - y.min()),
                    upper_arm_m=float(np.linalg.norm(j[elbow] - j[shoulder])),
                    forearm_m=float(np.linalg.norm(j[wrist] - j[elbow])),
                    source="default" if not b.any() else "betas")


def scaled_to(size: BodySize, height_m: float) -> BodySize:
    """``size`` scaled uniformly to ``height_m``."""
    s = height_m / size.height_m
    return replace(size, height_m=float(height_m), shoulder_m=size.shoulder_m * s, upper_arm_m=size.upper_arm_m * s,
                   forearm_m=size.forearm_m * s, source="height")


def shape_basis(bundle: ModelBundle, asset: BodyAsset) -> ShapeBasis:
    """The shape basis of a SMPL-X asset, read once per bundle: from its ``.npz``, else (an official ``.pkl``) from
    the body model the ``smplx`` library builds."""
    def build() -> ShapeBasis:
        if asset.path.suffix == ".npz":
            return ShapeBasis.read(asset.path)
        model = bundle.bodies.get(asset.id).model
        v = model.v_template.detach().double().cpu().numpy()
        dirs = model.shapedirs[:, :, :BETAS].detach().double().cpu().numpy()
        reg = model.J_regressor.detach().double().cpu().numpy()
        return ShapeBasis(v[:, 1], dirs[:, 1], reg @ v, np.einsum("jv,vcb->jcb", reg, dirs))

    return once_per(bundle.bodies, ("shape-basis", asset.id), build)


def requested_size(bundle: ModelBundle, gender: str = "neutral", betas: ArrayLike | None = None,
                   height_m: float | None = None) -> BodySize:
    """The size of the body a request asks for: the SMPL-X body of ``gender`` this deployment poses, shaped by
    ``betas`` (default zeros), or its default shape scaled to ``height_m``."""
    from service.core.bodies.registry import body_model_id
    from service.core.errors import CoreError

    if betas is not None and height_m is not None:
        raise CoreError("give betas or a body height, not both", field="body_height_m")
    if height_m is not None and not HEIGHT_RANGE_M[0] <= height_m <= HEIGHT_RANGE_M[1]:
        raise CoreError(f"body height must lie in {HEIGHT_RANGE_M[0]}–{HEIGHT_RANGE_M[1]} m", field="body_height_m")
    asset = bundle.bodies.asset(body_model_id(bundle.bodies, gender))
    size = body_size(shape_basis(bundle, asset), betas)
    return scaled_to(size, height_m) if height_m is not None else size
