"""Meshes packed into a job's stored request: the validated vertex and face arrays as base64 of their little-endian
bytes inside the request's JSON. The job store writes and reads a few long strings instead of a number per
coordinate, and the worker reads the arrays back as they were validated, with neither a JSON parse of the numbers
nor a second validation (both job backends keep requests as JSON)."""

from __future__ import annotations

import base64

import numpy as np

PACKED = "packed"  # the key of a packed mesh; a request's own meshes have vertices+faces or data+format
INDEX_DTYPES = ("<i4", "<i8")


def pack_mesh(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """``{"packed": ...}`` of (V, 3) float vertices and (F, 3) integer faces: float64 vertices (the values as
    parsed), faces as int32 where every index fits, else int64."""
    index = INDEX_DTYPES[0] if not len(faces) or int(faces.max()) < 2**31 else INDEX_DTYPES[1]
    return {PACKED: {"vertices": _b64(vertices, "<f8"), "faces": _b64(faces, index), "index_dtype": index}}


def is_packed(mesh: dict) -> bool:
    return PACKED in mesh


def unpack_mesh(mesh: dict) -> tuple[np.ndarray, np.ndarray]:
    """The (V, 3) float64 vertices and (F, 3) int64 faces of a packed mesh (writable copies)."""
    packed = mesh[PACKED]
    index = packed["index_dtype"]
    if index not in INDEX_DTYPES:
        raise ValueError(f"a packed mesh's faces are {index!r}, not one of {INDEX_DTYPES}")
    vertices = np.frombuffer(base64.b64decode(packed["vertices"]), dtype="<f8").reshape(-1, 3)
    faces = np.frombuffer(base64.b64decode(packed["faces"]), dtype=index).reshape(-1, 3)
    return vertices.astype(np.float64), faces.astype(np.int64)


def _b64(a: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")
