"""Mesh ingestion: decode, validate and repair the meshes clients send, with errors that name the field.

Real meshes are messy: exported scenes have duplicate vertices, zero-area slivers, repeated faces and holes. We
accept all of that, repair what is cheap to repair (merge duplicates, drop degenerate and repeated faces, drop
unreferenced vertices) and report each repair, but refuse what cannot be meant (non-finite numbers, indices out of
range, no area at all, a mesh a kilometre across).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import io
from dataclasses import asdict, dataclass

import numpy as np
import trimesh

from service.core.errors import MeshError, MeshTooLarge

FORMATS = ("ply", "obj", "stl", "glb", "off")

# Plausible extents (largest bounding-box side, metres). Objects are grasped by one hand; receptacles and obstacles
# are furniture or room parts. Outside these ranges a mesh is almost always in the wrong unit.
OBJECT_EXTENT_M = (0.005, 2.0)
SCENE_EXTENT_M = (0.01, 50.0)


@dataclass(frozen=True)
class MeshLimits:
    """Size limits for one mesh; over any of them the request is answered with 413."""

    max_vertices: int = 1_000_000
    max_faces: int = 2_000_000
    max_bytes: int = 48 * 1024 * 1024


@dataclass(frozen=True)
class RepairReport:
    """What ingestion changed in a mesh, and whether the result is watertight."""

    input_vertices: int
    input_faces: int
    merged_vertices: int
    removed_degenerate_faces: int
    removed_duplicate_faces: int
    removed_unreferenced_vertices: int
    watertight: bool

    @property
    def repaired(self) -> bool:
        return bool(self.merged_vertices or self.removed_degenerate_faces or self.removed_duplicate_faces
                    or self.removed_unreferenced_vertices)

    def as_dict(self) -> dict:
        return {**asdict(self), "repaired": self.repaired}


def content_hash(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Stable hash of a mesh's raw arrays, used as cache key for acceleration structures."""
    h = hashlib.blake2b(digest_size=16)
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    h.update(np.asarray(v.shape, dtype=np.int64).tobytes())
    h.update(v.tobytes())
    h.update(np.asarray(f.shape, dtype=np.int64).tobytes())
    h.update(f.tobytes())
    return h.hexdigest()


def _triples(raw: object, dtype: type | None, *, field: str, noun: str, example: str, limit: int) -> np.ndarray:
    """``raw`` as an (N, 3) array, or a MeshError/MeshTooLarge naming ``field`` (``noun`` = "vertices"/"faces")."""
    code = f"malformed_{noun}"
    try:
        a = np.asarray(raw, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise MeshError(f"{field} must be a list of {example}", field=field, code=code) from exc
    if a.size == 0:
        raise MeshError(f"{field.rsplit('.', 1)[0]} has no {noun}", field=field, code=f"no_{noun}")
    if a.ndim != 2 or a.shape[1] != 3:
        raise MeshError(f"{field} must have shape (N, 3), got {a.shape}", field=field, code=code)
    if len(a) > limit:
        raise MeshTooLarge(f"{field.rsplit('.', 1)[0]} has {len(a)} {noun}; the limit is {limit}", field=field,
                           details={"limit": limit, "value": len(a)})
    return a


def validate_arrays(vertices: object, faces: object, *, field: str,
                    limits: MeshLimits = MeshLimits()) -> tuple[np.ndarray, np.ndarray]:
    """Check raw vertex/face arrays and return them as float64 (V,3) and int64 (F,3) numpy arrays."""
    v = _triples(vertices, np.float64, field=f"{field}.vertices", noun="vertices", example="[x, y, z] numbers",
                 limit=limits.max_vertices)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise MeshError(f"{field}.vertices[{i}] has a non-finite coordinate", field=f"{field}.vertices[{i}]",
                        code="non_finite")
    f_raw = _triples(faces, None, field=f"{field}.faces", noun="faces", example="[i, j, k] vertex indices",
                     limit=limits.max_faces)
    whole_floats = f_raw.dtype.kind == "f" and np.isfinite(f_raw).all() and (f_raw == np.round(f_raw)).all()
    if f_raw.dtype.kind not in "iu" and not whole_floats:
        raise MeshError(f"{field}.faces must hold integer vertex indices", field=f"{field}.faces",
                        code="malformed_faces")
    f = f_raw.astype(np.int64)
    out = (f < 0) | (f >= len(v))
    if out.any():
        i = int(np.argmax(out.any(axis=1)))
        j = int(np.argmax(out[i]))
        raise MeshError(
            f"{field}.faces[{i}] refers to vertex {int(f[i, j])}, but the mesh has {len(v)} vertices",
            field=f"{field}.faces[{i}]", code="face_index_out_of_range",
            details={"index": int(f[i, j]), "vertex_count": len(v)},
        )
    return v, f


def decode_mesh_bytes(data: str, fmt: str, *, field: str,
                      limits: MeshLimits = MeshLimits()) -> tuple[np.ndarray, np.ndarray]:
    """Decode a base64 mesh file (PLY/OBJ/STL/GLB/OFF) into validated vertex and face arrays."""
    fmt = fmt.lower()
    if fmt not in FORMATS:
        raise MeshError(f"{field}.format {fmt!r} is not supported; use one of {', '.join(FORMATS)}",
                        field=f"{field}.format", code="unsupported_format", details={"supported": list(FORMATS)})
    approx = len(data) * 3 // 4
    if approx > limits.max_bytes:
        raise MeshTooLarge(f"{field}.data decodes to about {approx} bytes; the limit is {limits.max_bytes}",
                           field=f"{field}.data", details={"limit": limits.max_bytes, "value": approx})
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise MeshError(f"{field}.data is not valid base64", field=f"{field}.data",
                        code="undecodable_mesh") from exc
    try:
        loaded = trimesh.load(io.BytesIO(raw), file_type=fmt, process=False)
        if isinstance(loaded, trimesh.Scene):  # GLB/OBJ files with several parts: one mesh in world placement
            loaded = loaded.to_mesh() if loaded.geometry else None
    except Exception as exc:  # trimesh's loaders raise anything from ValueError to struct.error on bad bytes
        raise MeshError(f"{field}.data could not be read as {fmt.upper()}: {exc}", field=f"{field}.data",
                        code="undecodable_mesh") from exc
    faces = getattr(loaded, "faces", None)
    vertices = getattr(loaded, "vertices", None)
    if vertices is None or len(vertices) == 0:
        raise MeshError(f"{field}.data holds no vertices", field=f"{field}.data", code="no_vertices")
    if faces is None or len(faces) == 0:
        raise MeshError(f"{field}.data holds no faces", field=f"{field}.data", code="no_faces")
    return validate_arrays(vertices, faces, field=field, limits=limits)


def repair(vertices: np.ndarray, faces: np.ndarray, *, field: str) -> tuple[trimesh.Trimesh, RepairReport]:
    """Merge duplicate vertices, drop degenerate/duplicate faces and unused vertices; refuse a mesh with no area."""
    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    n_v0, n_f0 = len(mesh.vertices), len(mesh.faces)
    mesh.merge_vertices()
    merged = n_v0 - len(mesh.vertices)
    keep = mesh.nondegenerate_faces(height=1e-9)
    degenerate = int((~keep).sum())
    if degenerate:
        mesh.update_faces(keep)
    if len(mesh.faces) == 0:
        raise MeshError(f"{field} is degenerate: every face has zero area", field=field, code="degenerate_mesh")
    unique = mesh.unique_faces()
    duplicates = int((~unique).sum())
    if duplicates:
        mesh.update_faces(unique)
    n_v1 = len(mesh.vertices)
    mesh.remove_unreferenced_vertices()
    unreferenced = n_v1 - len(mesh.vertices)
    if mesh.area <= 1e-12:
        raise MeshError(f"{field} has zero surface area", field=field, code="degenerate_mesh")
    report = RepairReport(
        input_vertices=n_v0, input_faces=n_f0, merged_vertices=merged, removed_degenerate_faces=degenerate,
        removed_duplicate_faces=duplicates, removed_unreferenced_vertices=unreferenced,
        watertight=bool(mesh.is_watertight),
    )
    return mesh, report


def check_scale(mesh: trimesh.Trimesh, *, field: str, extent_range: tuple[float, float]) -> None:
    """Refuse a mesh whose size says it is not in metres (e.g. a cup exported in millimetres)."""
    size = float(np.max(mesh.extents))
    lo, hi = extent_range
    if not lo <= size <= hi:
        hint = " — meshes are in metres; was it exported in millimetres or centimetres?" if size > hi else ""
        raise MeshError(
            f"{field} is {size:.4g} m across, outside the plausible range {lo}–{hi} m{hint}",
            field=field, code="implausible_scale", details={"extent_m": size, "range_m": [lo, hi]},
        )


def validate_rotation(rotation: object, *, field: str, tol: float = 1e-3) -> np.ndarray:
    """Check that a 3x3 matrix is a proper rotation (orthonormal, det +1) and return it as float64."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.isfinite(r).all():
        raise MeshError(f"{field} must be a finite 3x3 matrix", field=field, code="invalid_pose")
    if np.abs(r @ r.T - np.eye(3)).max() > tol or abs(np.linalg.det(r) - 1.0) > tol:
        raise MeshError(f"{field} is not a rotation matrix (orthonormal with determinant +1)", field=field,
                        code="invalid_pose")
    return r


def pose_mesh(mesh: trimesh.Trimesh, rotation: np.ndarray | None, translation: np.ndarray | None) -> trimesh.Trimesh:
    """Return a copy of ``mesh`` with world = R·v + t applied (DESIGN §3)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if rotation is not None:
        v = v @ np.asarray(rotation, dtype=np.float64).T
    if translation is not None:
        v = v + np.asarray(translation, dtype=np.float64)
    return trimesh.Trimesh(v, mesh.faces.copy(), process=False, validate=False)


def part_labels(mesh: trimesh.Trimesh) -> np.ndarray:
    """Connected-part label of every face."""
    return trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))


def watertight_parts(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Per part label: True where every edge of the part's faces is shared by exactly two of them (trimesh's
    ``is_watertight`` of the part's submesh, all parts at once). Parts are edge-connected, so an edge's faces all
    belong to one part."""
    f = np.asarray(faces, dtype=np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, edge_of, counts = np.unique(edges[:, 0] * (int(f.max()) + 1) + edges[:, 1], return_inverse=True,
                                   return_counts=True)
    open_face = (counts[edge_of] != 2).reshape(3, -1).any(0)
    out = np.ones(int(labels.max()) + 1, dtype=bool)
    out[np.asarray(labels)[open_face]] = False
    return out
