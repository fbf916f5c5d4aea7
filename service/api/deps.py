"""Dependencies injected into routes: settings and the process's ModelBundle."""

from __future__ import annotations

from fastapi import Request

from service.runtime import ModelBundle
from service.settings import Settings


def get_settings(request: Request) -> Settings:
    """The app's settings."""
    return request.app.state.settings


def get_bundle(request: Request) -> ModelBundle:
    """The process's models."""
    return request.app.state.bundle
