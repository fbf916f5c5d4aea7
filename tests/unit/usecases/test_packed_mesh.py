"""service/usecases/packed_mesh.py: a mesh packed into a stored job request comes back as the arrays that went in."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.usecases.packed_mesh import is_packed, pack_mesh, unpack_mesh


def test_a_packed_mesh_survives_json_with_every_float_and_index():
    rng = np.random.default_rng(0)
    v = rng.standard_normal((500, 3)) * np.array([1e-9, 1.0, 1e6])  # tiny, ordinary and large magnitudes
    v[0] = [0.1, -0.0, 1.0 / 3.0]
    f = rng.integers(0, 500, size=(900, 3))
    packed = json.loads(json.dumps(pack_mesh(v, f)))  # as a job store keeps it
    assert is_packed(packed) and not is_packed({"vertices": [], "faces": []})
    v2, f2 = unpack_mesh(packed)
    assert v2.dtype == np.float64 and f2.dtype == np.int64 and v2.flags.writeable and f2.flags.writeable
    assert np.array_equal(v2, v) and np.array_equal(f2, f)  # the same values: no arithmetic on the way
    assert packed["packed"]["index_dtype"] == "<i4"


def test_indices_past_int32_are_kept_as_int64_and_unknown_layouts_are_refused():
    f = np.array([[0, 1, 2**31 + 5]])
    packed = pack_mesh(np.zeros((3, 3)), f)
    assert packed["packed"]["index_dtype"] == "<i8" and np.array_equal(unpack_mesh(packed)[1], f)
    packed["packed"]["index_dtype"] = "<u2"
    with pytest.raises(ValueError, match="not one of"):
        unpack_mesh(packed)
