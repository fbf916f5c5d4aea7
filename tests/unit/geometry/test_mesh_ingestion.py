"""Mesh decoding, validation and repair in the core (no HTTP)."""

from __future__ import annotations

import base64

import numpy as np
import pytest
import trimesh

from service.core.errors import MeshError, MeshTooLarge
from service.core.geometry import mesh as meshes
from service.core.geometry.mesh import MeshLimits


def test_valid_arrays_come_back_typed():
    box = trimesh.creation.box()
    v, f = meshes.validate_arrays(box.vertices.tolist(), box.faces.tolist(), field="m")
    assert v.dtype == np.float64 and v.shape == (8, 3)
    assert f.dtype == np.int64 and f.shape == (12, 3)


@pytest.mark.parametrize(
    ("vertices", "faces", "code", "field"),
    [
        ([[0, 0, 0], [1, 0, 0], [0, float("nan"), 0]], [[0, 1, 2]], "non_finite", "m.vertices[2]"),
        ([[0, 0, 0], [1, 0, 0], [0, float("inf"), 0]], [[0, 1, 2]], "non_finite", "m.vertices[2]"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2], [0, 1, 3]], "face_index_out_of_range", "m.faces[1]"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, -1, 2]], "face_index_out_of_range", "m.faces[0]"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [], "no_faces", "m.faces"),
        ([], [[0, 1, 2]], "no_vertices", "m.vertices"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 1, 2]], "malformed_vertices", "m.vertices"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2, 0]], "malformed_faces", "m.faces"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1.5, 2]], "malformed_faces", "m.faces"),
    ],
)
def test_bad_arrays_name_the_field(vertices, faces, code, field):
    with pytest.raises(MeshError) as err:
        meshes.validate_arrays(vertices, faces, field="m")
    assert err.value.code == code
    assert err.value.field == field


def test_limits_raise_too_large():
    box = trimesh.creation.box()
    with pytest.raises(MeshTooLarge) as err:
        meshes.validate_arrays(box.vertices, box.faces, field="m", limits=MeshLimits(max_vertices=7))
    assert err.value.field == "m.vertices"
    with pytest.raises(MeshTooLarge):
        meshes.validate_arrays(box.vertices, box.faces, field="m", limits=MeshLimits(max_faces=11))
    data = base64.b64encode(trimesh.exchange.ply.export_ply(box)).decode()
    with pytest.raises(MeshTooLarge):
        meshes.decode_mesh_bytes(data, "ply", field="m", limits=MeshLimits(max_bytes=100))


@pytest.mark.parametrize("fmt", ["ply", "obj", "stl", "glb", "off"])
def test_every_format_decodes_to_the_same_geometry(fmt):
    box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    raw = box.export(file_type=fmt)
    raw = raw.encode() if isinstance(raw, str) else raw
    v, f = meshes.decode_mesh_bytes(base64.b64encode(raw).decode(), fmt, field="m")
    mesh, _ = meshes.repair(v, f, field="m")
    assert mesh.is_watertight
    np.testing.assert_allclose(mesh.bounds, box.bounds, atol=1e-6)
    assert mesh.volume == pytest.approx(box.volume, rel=1e-6)


def test_unknown_format_and_garbage_are_refused():
    with pytest.raises(MeshError) as err:
        meshes.decode_mesh_bytes("AAAA", "fbx", field="m")
    assert err.value.code == "unsupported_format" and err.value.field == "m.format"
    with pytest.raises(MeshError) as err:
        meshes.decode_mesh_bytes("not base64 at all!", "ply", field="m")
    assert err.value.code == "undecodable_mesh"
    with pytest.raises(MeshError) as err:
        meshes.decode_mesh_bytes(base64.b64encode(b"ply\nformat nonsense\n").decode(), "ply", field="m")
    assert err.value.code in {"undecodable_mesh", "no_vertices", "no_faces"}


def test_repair_merges_duplicates_and_drops_degenerate_and_repeated_faces():
    box = trimesh.creation.box()
    soup = box.copy()
    soup.unmerge_vertices()  # 36 vertices, each face its own three: typical of exported meshes
    v = np.asarray(soup.vertices)
    f = np.asarray(soup.faces)
    f = np.vstack([f, f[:2], [[0, 0, 1]]])  # two repeated faces and one degenerate
    mesh, report = meshes.repair(v, f, field="m")
    assert report.merged_vertices == 36 - 8
    assert report.removed_duplicate_faces == 2
    assert report.removed_degenerate_faces == 1
    assert report.repaired and report.watertight
    assert len(mesh.faces) == 12


def test_open_mesh_is_accepted_and_reported_not_watertight():
    box = trimesh.creation.box()
    mesh, report = meshes.repair(box.vertices, box.faces[:-2], field="m")
    assert not report.watertight and not report.repaired
    assert len(mesh.faces) == 10


def test_zero_area_mesh_is_refused():
    v = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]
    with pytest.raises(MeshError) as err:
        meshes.repair(np.asarray(v, float), np.asarray([[0, 1, 2], [1, 2, 3]]), field="m")
    assert err.value.code == "degenerate_mesh"


def test_scale_check_hints_at_millimetres():
    cup_mm = trimesh.creation.cylinder(radius=40.0, height=100.0)
    with pytest.raises(MeshError) as err:
        meshes.check_scale(cup_mm, field="object.mesh", extent_range=meshes.OBJECT_EXTENT_M)
    assert err.value.code == "implausible_scale" and "millimetres" in err.value.message
    meshes.check_scale(trimesh.creation.cylinder(radius=0.04, height=0.1), field="o",
                       extent_range=meshes.OBJECT_EXTENT_M)


def test_rotation_validation():
    meshes.validate_rotation(np.eye(3), field="r")
    with pytest.raises(MeshError):
        meshes.validate_rotation(np.diag([1.0, 1.0, -1.0]), field="r")  # a reflection
    with pytest.raises(MeshError):
        meshes.validate_rotation(2 * np.eye(3), field="r")


def test_content_hash_tracks_content():
    box = trimesh.creation.box()
    h = meshes.content_hash(box.vertices, box.faces)
    assert h == meshes.content_hash(box.vertices.copy(), box.faces.copy())
    moved = box.vertices.copy()
    moved[0, 0] += 1e-9
    assert h != meshes.content_hash(moved, box.faces)
