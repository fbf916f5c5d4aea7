"""What a process sets up before it serves: its ModelBundle, loaded as the settings say, and the grasp kernels
warmed up; for worker processes, a picklable factory that does both there.

The queue gets that factory and the job kinds' handler specs (:mod:`service.usecases.jobs`); it knows no models.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

from service.core.bundle import ModelBundle
from service.core.grasp import warm_up as warm_up_kernels
from service.settings import Settings

__all__ = ["ModelBundle", "bundle_loader", "load_bundle", "warm_up"]


def load_bundle(settings: Settings) -> ModelBundle:
    """The models as the settings name them (device, official model directory, mesh cache, torch threads)."""
    return ModelBundle.load(device=settings.device, model_dir=settings.model_dir, cache_size=settings.mesh_cache_size,
                            torch_threads=settings.torch_threads)


def warm_up(bundle: ModelBundle) -> float | None:
    """Compile the grasp kernels (or load them from numba's cache) before the first request; the seconds, or None
    when it failed (logged)."""
    return warm_up_kernels(bundle)


def bundle_loader(device: str, model_dir: str | None, cache_size: int,
                  torch_threads: int = 0) -> Callable[[], ModelBundle]:
    """A worker's bundle factory (picklable, for the processes the queue spawns): the models, and the grasp kernels
    warm before the first job."""
    return functools.partial(_worker_bundle, device, model_dir, cache_size, torch_threads)


def _worker_bundle(device: str, model_dir: str | None, cache_size: int, torch_threads: int) -> ModelBundle:
    bundle = ModelBundle.load(device=device, model_dir=Path(model_dir) if model_dir else None,
                              cache_size=cache_size, torch_threads=torch_threads)
    warm_up(bundle)
    return bundle
