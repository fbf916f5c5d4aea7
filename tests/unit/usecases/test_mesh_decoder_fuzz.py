"""Property fuzzing of the mesh decoders (PLY, OBJ, STL, GLB, OFF and the base64 around them): whatever the bytes,
decoding a request's mesh either gives a mesh or raises a CoreError with a named code (a 4xx), never anything else
(a 500), never a hang past a few seconds; and a tiny file claiming a billion vertices is refused without allocating
for them. Derandomized (the same cases every run) and bounded (``EXAMPLES`` cases a strategy and format)."""

from __future__ import annotations

import base64
import json
import struct
import tracemalloc
from datetime import timedelta

import pytest
import trimesh
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.api.app import create_app
from service.core.errors import CoreError
from service.core.geometry.mesh import MeshLimits
from service.schemas.common import MESH_FORMATS, MeshIn, ObjectIn
from service.settings import Settings
from service.usecases.scene_input import object_from_request
from tests.helpers.paths import ROOT

EXAMPLES = 400
# Every code a bad mesh may get (docs/api.md, Errors); each maps to a 4xx in service/api/errors.py.
NAMED = {"undecodable_mesh", "unsupported_format", "no_vertices", "no_faces", "non_finite", "malformed_vertices",
         "malformed_faces", "face_index_out_of_range", "degenerate_mesh", "implausible_scale", "mesh_too_large",
         "invalid_pose"}
LIMITS = MeshLimits(max_vertices=100_000, max_faces=200_000, max_bytes=1_000_000)
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, database=None, deadline=timedelta(seconds=5),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
BILLION = 1_000_000_000


def _valid_files() -> dict[str, list[bytes]]:
    box = trimesh.creation.box((0.1, 0.08, 0.12))
    out = {fmt: [box.export(file_type=fmt)] for fmt in MESH_FORMATS}
    out["ply"].append(trimesh.exchange.ply.export_ply(box, encoding="ascii"))
    out["stl"].append(trimesh.exchange.stl.export_stl_ascii(box).encode())
    return {fmt: [f if isinstance(f, bytes) else f.encode() for f in files] for fmt, files in out.items()}


VALID = _valid_files()


def decode(data: str, fmt: str) -> None:
    """What a request's object mesh goes through before the method sees it: base64, the format's decoder, checks,
    repair, the scale check. Anything but a named CoreError fails the property."""
    try:
        object_from_request(ObjectIn(mesh=MeshIn(data=data, format=fmt)), limits=LIMITS)
    except CoreError as exc:
        assert exc.code in NAMED, (exc.code, exc.message)


def b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode()


@st.composite
def mutated(draw, fmt: str) -> bytes:
    """A valid file with bytes flipped, cut, repeated or spliced in."""
    raw = bytearray(draw(st.sampled_from(VALID[fmt])))
    for _ in range(draw(st.integers(1, 8))):
        op = draw(st.sampled_from(["flip", "truncate", "insert", "repeat", "digits"]))
        i = draw(st.integers(0, max(0, len(raw) - 1)))
        if op == "flip" and raw:
            raw[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            del raw[i:]
        elif op == "insert":
            raw[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "repeat":
            raw[i:i] = raw[i:i + draw(st.integers(1, 64))] * draw(st.integers(1, 4))
        else:  # a number where one is expected: the size fields of the text formats
            raw[i:i] = str(draw(st.sampled_from([0, -1, 2**31, 2**63, BILLION, 10**30]))).encode()
    return bytes(raw)


@st.composite
def lying_header(draw, fmt: str) -> bytes:
    """A file whose header claims sizes (vertex and face counts, lengths) its body does not have."""
    n = draw(st.sampled_from([0, 1, 3, 2**16, 2**31 - 1, BILLION, 2**32 - 1, 2**63 - 1]))
    m = draw(st.sampled_from([0, 1, 12, BILLION, 2**32 - 1]))
    body = draw(st.binary(max_size=256))
    if fmt == "ply":
        enc = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]))
        kind = draw(st.sampled_from(["float", "double", "uchar", "int"]))
        return (f"ply\nformat {enc} 1.0\nelement vertex {n}\nproperty {kind} x\nproperty {kind} y\n"
                f"property {kind} z\nelement face {m}\nproperty list uchar int vertex_indices\nend_header\n").encode() \
            + body
    if fmt == "off":
        return f"OFF\n{n} {m} 0\n".encode() + body
    if fmt == "stl":
        return b"\0" * 80 + struct.pack("<I", n % 2**32) + body
    if fmt == "obj":
        return b"".join(draw(st.lists(st.sampled_from([
            b"v 0 0 0\n", b"v 1e308 1e308 1e308\n", b"v nan 0 0\n", f"f 1 2 {n}\n".encode(), b"f -1 -2 -3\n",
            b"f 1/1/1 2/2/2 3/3/3\n", b"vt 0 0\n", b"vn 0 0 1\n", b"o part\n", b"usemtl x\n", b"mtllib none.mtl\n"]),
            max_size=30))) + body
    # GLB: a JSON chunk whose accessors claim counts, strides and offsets over a short binary chunk
    accessor = {"bufferView": 0, "componentType": draw(st.sampled_from([5120, 5121, 5123, 5125, 5126, 1])),
                "count": n, "type": draw(st.sampled_from(["SCALAR", "VEC3", "MAT4", "BOGUS"])),
                "byteOffset": draw(st.sampled_from([0, 4, m]))}
    gltf = {"asset": {"version": "2.0"}, "buffers": [{"byteLength": len(body)}],
            "bufferViews": [{"buffer": 0, "byteLength": m, "byteStride": draw(st.sampled_from([None, 12, m]))}],
            "accessors": [accessor, {**accessor, "type": "SCALAR"}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1,
                                        "mode": draw(st.sampled_from([4, 0, 99]))}]}],
            "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0}
    js = json.dumps(gltf).encode()
    js += b" " * (-len(js) % 4)
    bin_ = body + b"\0" * (-len(body) % 4)
    return (b"glTF" + struct.pack("<II", 2, 12 + 8 + len(js) + 8 + len(bin_)) + struct.pack("<I", len(js)) + b"JSON"
            + js + struct.pack("<I", len(bin_)) + b"BIN\0" + bin_)


@pytest.mark.parametrize("fmt", MESH_FORMATS)
@FUZZ
@given(data=st.data())
def test_mutated_files_decode_or_get_a_named_4xx(fmt, data):
    decode(b64(data.draw(mutated(fmt))), fmt)


@pytest.mark.parametrize("fmt", MESH_FORMATS)
@FUZZ
@given(data=st.data())
def test_lying_headers_decode_or_get_a_named_4xx(fmt, data):
    decode(b64(data.draw(lying_header(fmt))), fmt)


@pytest.mark.parametrize("fmt", MESH_FORMATS)
@FUZZ
@given(raw=st.binary(max_size=2048))
def test_random_bytes_get_a_named_4xx(fmt, raw):
    decode(b64(raw), fmt)


@FUZZ
@given(text=st.text(alphabet=st.characters(codec="ascii"), max_size=200), fmt=st.sampled_from(MESH_FORMATS))
def test_malformed_base64_gets_a_named_4xx(text, fmt):
    decode(text, fmt)


@pytest.mark.parametrize("fmt", MESH_FORMATS)
def test_a_tiny_file_claiming_a_billion_vertices_is_refused_without_allocating(fmt):
    liars = {
        "ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y"
               b"\nproperty float z\nelement face 1000000000\nproperty list uchar int vertex_indices\nend_header\n"
               + b"\0" * 64,
        "off": b"OFF\n1000000000 1000000000 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
        "stl": b"\0" * 80 + struct.pack("<I", BILLION) + b"\0" * 100,
        "obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 1000000000\n",
    }
    raw = liars.get(fmt)
    if raw is None:  # glb: the same claim in an accessor
        js = json.dumps({"asset": {"version": "2.0"}, "buffers": [{"byteLength": 36}],
                         "bufferViews": [{"buffer": 0, "byteLength": 36}],
                         "accessors": [{"bufferView": 0, "componentType": 5126, "count": BILLION, "type": "VEC3"}],
                         "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}], "nodes": [{"mesh": 0}],
                         "scenes": [{"nodes": [0]}], "scene": 0}).encode()
        js += b" " * (-len(js) % 4)
        raw = (b"glTF" + struct.pack("<II", 2, 12 + 8 + len(js) + 8 + 36) + struct.pack("<I", len(js)) + b"JSON" + js
               + struct.pack("<I", 36) + b"BIN\0" + b"\0" * 36)
    assert len(raw) < 1024
    tracemalloc.start()
    try:
        with pytest.raises(CoreError) as refused:
            object_from_request(ObjectIn(mesh=MeshIn(data=b64(raw), format=fmt)), limits=MeshLimits())
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert refused.value.code in NAMED
    assert peak < 16 * 2**20, f"{peak / 2**20:.0f} MiB traced while refusing a {len(raw)}-byte {fmt} file"


def test_through_http_bad_files_are_4xx_with_the_error_envelope(bundle, tmp_path):
    """The same property end to end in-process: a mutated file as the object of a request is a 4xx naming a code."""
    example = json.loads((ROOT / "openapi/examples/reaching_field_shelf.json").read_text())

    with TestClient(create_app(Settings(workers=0, data_dir=tmp_path), bundle=bundle)) as c:

        @settings(max_examples=40, derandomize=True, database=None, deadline=timedelta(seconds=10),
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
        @given(fmt=st.sampled_from(MESH_FORMATS), data=st.data())
        def check(fmt, data):
            raw = data.draw(st.one_of(mutated(fmt), lying_header(fmt)))
            body = {**example, "object": {"mesh": {"data": b64(raw), "format": fmt}}}
            r = c.post("/v1/reaching-field", json=body)
            assert r.status_code < 500, r.text
            if r.status_code >= 400:
                assert r.json()["error"]["code"] in NAMED | {"unreachable"}, r.text

        check()
