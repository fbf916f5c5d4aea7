"""How commands set up computation: torch threads and the model bundle on the CPU, from the service's settings."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle
    from service.settings import Settings


def set_torch_threads(count: int | None = None) -> None:
    """Use ``count`` torch threads; when ``count`` is None, GRASP_TORCH_THREADS (1 when that is 0 or unset)."""
    import torch

    if count is None:
        from service.settings import Settings

        count = Settings().torch_threads or 1
    torch.set_num_threads(count)


def load_cpu_bundle(settings: Settings) -> ModelBundle:
    """The model bundle on the CPU, with the settings' model folder and torch threads (as the eval commands use it)."""
    from service.core.bundle import ModelBundle

    return ModelBundle.load(device="cpu", model_dir=settings.model_dir, torch_threads=settings.torch_threads)
