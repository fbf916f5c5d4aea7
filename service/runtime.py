"""What a process sets up before it serves: its ModelBundle, loaded as the settings say, and what its inference
needs made ready (:func:`prepare_inference`); for worker processes, a picklable factory that does both there.

The API process defers the inference side to the first request that needs it unless ``GRASP_API_PRELOAD`` says
otherwise: serving jobs takes mesh checks and ray casts, not torch (``docs/decisions/lean-api.md``). Workers prepare
everything before their first job. The queue gets the workers' factory and the job kinds' handler specs
(:mod:`service.usecases.jobs`); it knows no models.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

from service.core.bundle import ModelBundle
from service.core.cache import DiskCache, once_per
from service.memory import configure_process, eager_optimisers, release
from service.settings import Settings

__all__ = ["ModelBundle", "bundle_loader", "bundle_loader_for", "load_bundle", "prepare_inference",
           "warm_up_wholebody"]
log = logging.getLogger("service.runtime")
_PREPARING = threading.Lock()  # one preparation at a time: concurrent first requests wait for the same one
LAZY_DEVICES = ("auto", "cpu")  # GRASP_DEVICE values the API may resolve on first use; a named GPU is checked at start


def load_bundle(settings: Settings) -> ModelBundle:
    """The API process's models as the settings name them (device, official model directory, mesh and disk caches,
    torch threads), its allocator set up first (:func:`service.memory.configure_process`). The assets are found and
    hashed here; torch and the inference kernels only with ``GRASP_API_PRELOAD`` (:func:`prepare_inference`), else
    on the first request that needs them. A named GPU is resolved here, so that a missing one stops the start."""
    configure_process(optimisers=False)
    bundle = ModelBundle.load(device=settings.device, model_dir=settings.model_dir,
                              cache_size=settings.mesh_cache_size, torch_threads=settings.torch_threads,
                              disk_cache=disk_cache(cache_dir(settings), settings.disk_cache_mb), inference_only=True,
                              scene_cache_mb=settings.scene_cache_mb, defer_torch=True)
    if settings.api_preload:
        prepare_inference(bundle)
    elif settings.device.strip().lower() not in LAZY_DEVICES:
        bundle.device  # noqa: B018 (resolves it: raises for a GPU that is not there)
    return bundle


def prepare_inference(bundle: ModelBundle) -> float:
    """Make ``bundle`` ready for synchronous inference: torch in (its device and threads, Adam without the compiler:
    :func:`service.memory.eager_optimisers`), the hand model built and the grasp polish's kernels compiled or loaded
    from numba's cache. Once per bundle (callers at the same time wait for the one preparation); the seconds the
    preparation took."""
    with _PREPARING:
        return once_per(bundle, "inference-prepared", lambda: _prepare(bundle))


def _prepare(bundle: ModelBundle) -> float:
    from service.core.grasp import warm_up as warm_up_kernels

    t0 = time.perf_counter()
    eager_optimisers()
    bundle.device  # noqa: B018 (torch, the device, the threads)
    warm_up_kernels(bundle)  # (a failure is logged; the first grasp then pays for it and reports what is missing)
    seconds = time.perf_counter() - t0
    log.info("inference ready in %.1f s", seconds)
    return seconds


def cache_dir(settings: Settings) -> str | None:
    """The folder of the disk cache (``GRASP_DATA_DIR/cache``), or None when ``GRASP_DISK_CACHE_MB`` is 0."""
    return str(Path(settings.data_dir) / "cache") if settings.disk_cache_mb > 0 else None


def disk_cache(folder: str | None, max_mb: int) -> DiskCache | None:
    """The disk cache in ``folder`` of at most ``max_mb`` MiB, or None without a folder."""
    return DiskCache(folder, max_bytes=max_mb << 20) if folder else None


def bundle_loader(device: str, model_dir: str | None, cache_size: int, torch_threads: int = 0,
                  cache_folder: str | None = None, cache_mb: int = 0, wholebody: bool = False,
                  scene_cache_mb: int = 0) -> Callable[[], ModelBundle]:
    """A worker's bundle factory (picklable, for the processes the queue spawns): the models, and the grasp kernels
    warm before the first job; ``cache_folder`` (``cache_mb`` MiB) is the disk cache it shares; ``wholebody`` also
    warms the whole-body path (:func:`warm_up_wholebody`); ``scene_cache_mb`` bounds its scenes in memory."""
    return functools.partial(_worker_bundle, device, model_dir, cache_size, torch_threads, cache_folder, cache_mb,
                             wholebody, scene_cache_mb)


def bundle_loader_for(settings: Settings, *, wholebody: bool = True) -> Callable[[], ModelBundle]:
    """:func:`bundle_loader` with the settings' device, models, caches and threads; the whole-body path is warmed
    when ``wholebody`` (the workers run the service's own job kinds) and ``GRASP_WORKER_WARM_UP`` say so."""
    return bundle_loader(settings.device, str(settings.model_dir) if settings.model_dir else None,
                         settings.mesh_cache_size, settings.torch_threads, cache_dir(settings), settings.disk_cache_mb,
                         wholebody and settings.worker_warm_up, settings.scene_cache_mb)


def _worker_bundle(device: str, model_dir: str | None, cache_size: int, torch_threads: int,
                   cache_folder: str | None = None, cache_mb: int = 0, wholebody: bool = False,
                   scene_cache_mb: int = 0) -> ModelBundle:
    configure_process()
    bundle = ModelBundle.load(device=device, model_dir=Path(model_dir) if model_dir else None,
                              cache_size=cache_size, torch_threads=torch_threads,
                              disk_cache=disk_cache(cache_folder, cache_mb), inference_only=True,
                              scene_cache_mb=scene_cache_mb)
    prepare_inference(bundle)
    if wholebody:
        warm_up_wholebody(bundle)
    release()  # what loading and warming left free goes back to the system before the first job
    return bundle


def warm_up_wholebody(bundle: ModelBundle, iterations: int = 3) -> float | None:
    """One small whole-body run (a cup on a stool, ``iterations`` per stage) so that a worker's first job finds the
    networks and body models loaded and every kernel compiled; the seconds, or None when it failed (logged: then
    the first job pays for it, and reports what is missing)."""
    import numpy as np
    import trimesh

    from service.core.geometry.sdf import MeshSDF
    from service.core.wholebody.pipeline import synthesize_wholebody
    from service.procedural import scenes

    t0 = time.perf_counter()
    try:
        synthesize_wholebody(bundle, scenes.place(scenes.cup(), 0.0, 0.0, 0.25), scenes.stool(), "right",
                             max_iterations=iterations)
        open_box = trimesh.creation.box()  # the winding numbers of open receptacles (the stool takes ray parity)
        MeshSDF(open_box.vertices, open_box.faces[1:]).winding_number(np.zeros((1, 3)))
    except Exception:
        log.exception("warming the whole-body path failed")
        return None
    seconds = time.perf_counter() - t0
    log.info("whole-body path ready in %.1f s", seconds)
    return seconds
