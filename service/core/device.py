"""Which torch device to run on: ``auto`` takes a CUDA GPU when one is present, else the CPU."""

from __future__ import annotations

import torch


def resolve_device(name: str = "auto") -> torch.device:
    """Turn a ``GRASP_DEVICE`` value into a usable torch device, refusing a GPU that is not there."""
    name = (name or "auto").strip().lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"GRASP_DEVICE={name!r} but no CUDA device is available; use 'auto' or 'cpu'")
    return device
