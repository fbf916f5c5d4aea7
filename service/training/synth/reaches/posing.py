"""Stored reach parameters posed by the ``smplx`` library itself, on the full mesh: the reference the solver's own
body is checked against."""

from __future__ import annotations

import functools
import warnings

import numpy as np
import torch

from service.core.bodies import assets as body_assets
from service.core.bodies.joints import NUM_SMPLX_JOINTS
from service.core.bodies.layout import split_full_pose


@functools.cache
def _smplx_module(gender: str) -> torch.nn.Module:
    import smplx

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return smplx.create(str(body_assets.STANDIN_DIR), model_type="smplx", gender=gender, num_betas=10, ext="npz",
                            use_pca=False, flat_hand_mean=True, batch_size=1)


def smplx_model(gender: str, batch_size: int = 1) -> torch.nn.Module:
    """The stand-in SMPL-X of a gender from the smplx library (the independent reference the records are checked on),
    built once per process and set to ``batch_size``."""
    model = _smplx_module(gender)
    model.batch_size = batch_size  # its static landmark arrays follow this; every other input is given
    return model


def pose_smplx(gender: str, fullpose: np.ndarray, transl: np.ndarray, betas: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [B,V,3] and the 55 joints [B,55,3] (float64 numpy) of stored parameters, posed by smplx."""
    n = len(fullpose)
    if n > 128:
        parts = [pose_smplx(gender, fullpose[i:i + 128], transl[i:i + 128], betas[i:i + 128])
                 for i in range(0, n, 128)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    fp = torch.as_tensor(np.asarray(fullpose), dtype=torch.float32)
    model = smplx_model(gender, n)
    with torch.no_grad():
        out = model(betas=torch.as_tensor(betas, dtype=torch.float32), **split_full_pose(fp),
                    transl=torch.as_tensor(transl, dtype=torch.float32), expression=torch.zeros(n, 10))
    return out.vertices.double().numpy(), out.joints[:, :NUM_SMPLX_JOINTS].double().numpy()
