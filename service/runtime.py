"""What a process sets up before it serves: its ModelBundle, loaded as the settings say, and the grasp kernels
warmed up; for worker processes, a picklable factory that does both there.

The queue gets that factory and the job kinds' handler specs (:mod:`service.usecases.jobs`); it knows no models.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from pathlib import Path

from service.core.bundle import ModelBundle
from service.core.cache import DiskCache
from service.core.grasp import warm_up as warm_up_kernels
from service.memory import configure_process, release
from service.settings import Settings

__all__ = ["ModelBundle", "bundle_loader", "bundle_loader_for", "load_bundle", "warm_up", "warm_up_wholebody"]
log = logging.getLogger("service.runtime")


def load_bundle(settings: Settings) -> ModelBundle:
    """The models as the settings name them (device, official model directory, mesh and disk caches, torch
    threads), for a service process (its allocator set up first: :func:`service.memory.configure_process`)."""
    configure_process()
    return ModelBundle.load(device=settings.device, model_dir=settings.model_dir, cache_size=settings.mesh_cache_size,
                            torch_threads=settings.torch_threads,
                            disk_cache=disk_cache(cache_dir(settings), settings.disk_cache_mb), inference_only=True,
                            scene_cache_mb=settings.scene_cache_mb)


def cache_dir(settings: Settings) -> str | None:
    """The folder of the disk cache (``GRASP_DATA_DIR/cache``), or None when ``GRASP_DISK_CACHE_MB`` is 0."""
    return str(Path(settings.data_dir) / "cache") if settings.disk_cache_mb > 0 else None


def disk_cache(folder: str | None, max_mb: int) -> DiskCache | None:
    """The disk cache in ``folder`` of at most ``max_mb`` MiB, or None without a folder."""
    return DiskCache(folder, max_bytes=max_mb << 20) if folder else None


def warm_up(bundle: ModelBundle) -> float | None:
    """Compile the grasp kernels and the standing-place stage's (or load them from numba's cache) before the first
    request, with the default body's model and the reach envelope loaded; the seconds, or None when the grasp
    kernels failed (logged)."""
    seconds = warm_up_kernels(bundle)
    warm_up_standing(bundle)
    return seconds


def warm_up_standing(bundle: ModelBundle) -> float | None:
    """One ReachingField with the default body's standing places (a cup on a stool); the seconds, or None when it
    failed (logged: then the first request pays for it)."""
    from service.core.geometry.scene import ObstacleScene
    from service.core.standing.body_reach import reaching_field_for_body
    from service.core.standing.body_size import requested_size
    from service.procedural import scenes

    t0 = time.perf_counter()
    try:
        cup = scenes.place(scenes.cup(), 0.0, 0.0, 0.25)
        reaching_field_for_body(bundle, cup.vertices, ObstacleScene.from_meshes([scenes.stool()]), "right",
                                requested_size(bundle))
    except Exception:
        log.exception("warming the standing-place stage failed")
        return None
    return time.perf_counter() - t0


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
    warm_up(bundle)
    if wholebody:
        warm_up_wholebody(bundle)
    release()  # what loading and warming left free goes back to the system before the first job
    return bundle


def warm_up_wholebody(bundle: ModelBundle, iterations: int = 3) -> float | None:
    """One small whole-body run (a cup on a stool, ``iterations`` per stage) so that a worker's first job finds the
    networks and body models loaded and every kernel compiled; the seconds, or None when it failed (logged: then
    the first job pays for it, and reports what is missing)."""
    from service.core.wholebody.pipeline import synthesize_wholebody
    from service.procedural import scenes

    t0 = time.perf_counter()
    try:
        synthesize_wholebody(bundle, scenes.place(scenes.cup(), 0.0, 0.0, 0.25), scenes.stool(), "right",
                             max_iterations=iterations)
    except Exception:
        log.exception("warming the whole-body path failed")
        return None
    seconds = time.perf_counter() - t0
    log.info("whole-body path ready in %.1f s", seconds)
    return seconds
