"""Meshes for requests: a ``MeshIn`` from a trimesh object, a mesh file, raw bytes or a ready dict."""

from __future__ import annotations

import base64
import os
from pathlib import Path
from typing import Any, Union

import numpy as np

FORMATS = ("ply", "obj", "stl", "glb", "off")
MeshLike = Union[Any, str, os.PathLike, dict]  # noqa: UP007  (trimesh.Trimesh, a path, or a MeshIn dict)


def mesh_in(mesh: MeshLike, format: str | None = None) -> dict:
    """A ``MeshIn`` (DESIGN §5): a trimesh object (or anything with ``vertices`` and ``faces``) as base64 binary
    PLY; a path as its file's bytes, the format from its suffix (or ``format``); bytes with ``format``; a dict as
    it is."""
    if isinstance(mesh, dict):
        return mesh
    if isinstance(mesh, bytes | bytearray):
        if format not in FORMATS:
            raise ValueError(f"bytes need a format, one of {FORMATS}")
        return {"data": base64.b64encode(bytes(mesh)).decode(), "format": format}
    if isinstance(mesh, str | os.PathLike):
        path = Path(mesh)
        fmt = format or path.suffix.lower().lstrip(".")
        if fmt not in FORMATS:
            raise ValueError(f"{path.name}: the service reads {', '.join(FORMATS)} files")
        return {"data": base64.b64encode(path.read_bytes()).decode(), "format": fmt}
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        import trimesh

        m = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces), process=False)
        return {"data": base64.b64encode(trimesh.exchange.ply.export_ply(m, encoding="binary")).decode(),
                "format": "ply"}
    raise TypeError(f"not a mesh: {type(mesh).__name__}")
