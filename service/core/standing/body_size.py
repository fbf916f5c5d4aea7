"""The size of the body a standing place is for: its height, shoulder height and arm lengths, from SMPL-X betas (the
shaped rest pose of the body model that poses it) or from a height alone (the default shape scaled to it)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch

from service.core.bodies.joints import ARM_CHAIN

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from service.core.bodies.models import SmplxBody
    from service.core.bundle import ModelBundle

Source = Literal["default", "betas", "height"]
HEIGHT_RANGE_M = (0.8, 2.5)  # heights a request may ask for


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


def body_size(body: SmplxBody, betas: ArrayLike | None = None) -> BodySize:
    """The measures of ``body`` shaped by ``betas`` [10] (zeros: its default shape) in its rest pose (SMPL-X's rest
    pose is y-up)."""
    from smplx.lbs import blend_shapes, vertices2joints

    b = torch.zeros(1, 10) if betas is None else torch.as_tensor(np.asarray(betas, dtype=np.float64).reshape(1, -1))
    model = body.model
    with torch.no_grad():
        v = model.v_template + blend_shapes(b.to(model.v_template.dtype), model.shapedirs)
        j = vertices2joints(model.J_regressor, v)[0].double().numpy()
    y = v[0, :, 1].double().numpy()
    _, shoulder, elbow, wrist = ARM_CHAIN["right"]
    return BodySize(height_m=float(y.max() - y.min()), shoulder_m=float(j[shoulder, 1] - y.min()),
                    upper_arm_m=float(np.linalg.norm(j[elbow] - j[shoulder])),
                    forearm_m=float(np.linalg.norm(j[wrist] - j[elbow])),
                    source="default" if betas is None or not np.any(betas) else "betas")


def scaled_to(size: BodySize, height_m: float) -> BodySize:
    """``size`` scaled uniformly to ``height_m``."""
    s = height_m / size.height_m
    return replace(size, height_m=float(height_m), shoulder_m=size.shoulder_m * s, upper_arm_m=size.upper_arm_m * s,
                   forearm_m=size.forearm_m * s, source="height")


def requested_size(bundle: ModelBundle, gender: str = "neutral", betas: ArrayLike | None = None,
                   height_m: float | None = None) -> BodySize:
    """The size of the body a request asks for: the SMPL-X body of ``gender`` this deployment poses, shaped by
    ``betas`` (default zeros), or its default shape scaled to ``height_m``."""
    from service.core.errors import CoreError
    from service.core.reach.pipeline import body_model_id

    if betas is not None and height_m is not None:
        raise CoreError("give betas or a body height, not both", field="body_height_m")
    if height_m is not None and not HEIGHT_RANGE_M[0] <= height_m <= HEIGHT_RANGE_M[1]:
        raise CoreError(f"body height must lie in {HEIGHT_RANGE_M[0]}–{HEIGHT_RANGE_M[1]} m", field="body_height_m")
    size = body_size(bundle.bodies.get(body_model_id(bundle.bodies, gender)), betas)
    return scaled_to(size, height_m) if height_m is not None else size
