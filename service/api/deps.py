"""Dependencies injected into routes: settings and the process's ModelBundle (made ready for inference first, for
the routes that run networks or body models: :func:`get_inference_bundle`)."""

from __future__ import annotations

import asyncio

from fastapi import Request

from service.runtime import ModelBundle, prepare_inference
from service.settings import Settings


def get_settings(request: Request) -> Settings:
    """The app's settings."""
    return request.app.state.settings


def get_bundle(request: Request) -> ModelBundle:
    """The process's models (what job submissions and ray casts need; torch may not be loaded)."""
    return request.app.state.bundle


def get_inference_bundle(request: Request) -> ModelBundle:
    """The process's models ready for inference: the first request that needs them waits for torch and the kernels
    (:func:`service.runtime.prepare_inference`; a sync dependency, so it waits in the thread pool)."""
    bundle = request.app.state.bundle
    prepare_inference(bundle)
    return bundle


async def ready_for_inference(bundle: ModelBundle) -> ModelBundle:
    """:func:`service.runtime.prepare_inference` off the event loop, for a route that knows only after its own checks
    (a job found, finished) that it needs it."""
    await asyncio.to_thread(prepare_inference, bundle)
    return bundle
