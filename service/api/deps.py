"""Dependencies injected into routes: settings and the process's ModelBundle."""

from __future__ import annotations

from fastapi import Request

from service.core.bundle import ModelBundle
from service.core.geometry.mesh import MeshLimits
from service.settings import Settings


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_bundle(request: Request) -> ModelBundle:
    return request.app.state.bundle


def get_mesh_limits(request: Request) -> MeshLimits:
    s: Settings = request.app.state.settings
    return MeshLimits(max_vertices=s.max_mesh_vertices, max_faces=s.max_mesh_faces, max_bytes=s.max_mesh_bytes)
