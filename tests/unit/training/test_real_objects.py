"""The real-object eval set: its catalogue, the fetch from a pinned wheel (a local one here: no index is needed), the
checks on load, and a tiny ``eval cgrasp --set real`` run."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import zipfile

import numpy as np
import pytest
import trimesh

from service.training.eval import real_objects as ro

STL_MEMBER = "pkg/meshes/box.stl"
OBJ_MEMBER = "pkg/meshes/seamed_box.obj"


def _seamed_box_obj() -> str:
    """A 2 x 1 x 1 box whose faces do not share vertices (as texture seams leave them): not watertight as read."""
    box = trimesh.creation.box(extents=(2.0, 1.0, 1.0))
    tri = box.vertices[box.faces].reshape(-1, 3)
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in tri]
    lines += [f"f {3 * i + 1} {3 * i + 2} {3 * i + 3}" for i in range(len(box.faces))]
    return "\n".join(lines) + "\n"


@pytest.fixture
def local_wheel(tmp_path):
    """A wheel file holding an OBJ and an STL member, with its Wheel record and a pip stand-in that copies it."""
    path = tmp_path / "src" / "pkg-1.0-py3-none-any.whl"
    path.parent.mkdir()
    stl = io.BytesIO()
    trimesh.creation.icosphere(subdivisions=2, radius=0.5).export(stl, file_type="stl")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(OBJ_MEMBER, _seamed_box_obj())
        z.writestr(STL_MEMBER, stl.getvalue())
    wheel = ro.Wheel("pkg", "1.0", path.name, hashlib.sha256(path.read_bytes()).hexdigest(), "MIT (test)", "local")
    calls = []

    def pip(args, dest):
        calls.append(args)
        shutil.copy(path, dest / path.name)

    return wheel, pip, calls


def _fetch(tmp_path, local_wheel, catalogue):
    wheel, pip, _ = local_wheel
    cache = tmp_path / "cache"
    return ro.fetch_real_objects(tmp_path / "set", catalogue=catalogue, wheels={"pkg": wheel}, cache=cache,
                                 pip=lambda args: pip(args, cache))


def test_catalogue_is_a_real_everyday_set():
    names = [o.name for o in ro.CATALOGUE]
    assert len(names) >= 25 and len(set(names)) == len(names)
    assert len({o.category for o in ro.CATALOGUE}) >= 8
    for o in ro.CATALOGUE:
        assert o.wheel in ro.WHEELS and o.members
        assert not o.offsets or len(o.offsets) == len(o.members)
        assert o.size_m is None or 0.04 <= o.size_m <= 0.30
    for w in ro.WHEELS.values():
        assert len(w.sha256) == 64 and w.licence and w.version in w.filename
        assert f"{w.package}=={w.version}" in w.pip_args()


def test_platform_wheels_are_asked_for_their_platform_whatever_the_host():
    args = ro.WHEELS["pybullet"].pip_args()
    assert args[args.index("--platform") + 1] == "manylinux2014_x86_64" and "--only-binary=:all:" in args


def test_fetch_normalises_joins_and_records_provenance(tmp_path, local_wheel):
    catalogue = (ro.RealObject("long_box", "box", "pkg", (OBJ_MEMBER,), 0.10),
                 ro.RealObject("box_and_ball", "toy", "pkg", (OBJ_MEMBER, STL_MEMBER), None, "two parts",
                               ((0.0, 0.0, 0.0), (3.0, 0.0, 0.0))))
    manifest = _fetch(tmp_path, local_wheel, catalogue)
    by_name = {e["name"]: e for e in manifest["objects"]}
    assert list(by_name) == ["long_box", "box_and_ball"]
    box = by_name["long_box"]
    # scaled so the largest side is 10 cm, the seams merged into one closed surface, centred
    np.testing.assert_allclose(sorted(box["extents_m"]), [0.05, 0.05, 0.10], atol=1e-6)
    assert box["watertight"] and box["faces"] == 12 and box["scale"] == pytest.approx(0.05)
    assert box["licence"] == "MIT (test)" and box["members"] == [OBJ_MEMBER] and box["wheel_sha256"]
    # the ball moved 3 m along x beside the box: from the box's far side (-1) to the ball's (3.5)
    assert by_name["box_and_ball"]["extents_m"][0] == pytest.approx(4.5, abs=1e-3)
    loaded = ro.load_real_objects(tmp_path / "set")
    assert [o.name for o in loaded] == ["long_box", "box_and_ball"]
    np.testing.assert_allclose(loaded[0].mesh.bounds.mean(0), 0.0, atol=1e-9)
    assert json.loads((tmp_path / "set" / ro.MANIFEST).read_text()) == manifest


def test_fetch_reuses_the_cached_wheel_and_refuses_a_wrong_one(tmp_path, local_wheel):
    wheel, _, calls = local_wheel
    catalogue = (ro.RealObject("long_box", "box", "pkg", (OBJ_MEMBER,), 0.10),)
    _fetch(tmp_path, local_wheel, catalogue)
    _fetch(tmp_path, local_wheel, catalogue)
    assert len(calls) == 1
    (tmp_path / "cache" / wheel.filename).write_bytes(b"not the pinned wheel")
    with pytest.raises(ValueError, match="sha256"):
        _fetch(tmp_path, local_wheel, catalogue)


def test_load_refuses_a_changed_file_and_names_the_fetch_command(tmp_path, local_wheel):
    with pytest.raises(FileNotFoundError, match="eval fetch-real"):
        ro.load_real_objects(tmp_path / "nothing")
    _fetch(tmp_path, local_wheel, (ro.RealObject("long_box", "box", "pkg", (OBJ_MEMBER,), 0.10),))
    ply = tmp_path / "set" / "long_box.ply"
    trimesh.load(ply).apply_scale(2.0).export(ply)
    with pytest.raises(ValueError, match="differs"):
        ro.load_real_objects(tmp_path / "set")


@pytest.mark.slow
def test_tiny_real_eval_reports_both_sets_per_object(tmp_path, local_wheel, random_bundle):
    from service.training.eval import cgrasp_real

    _fetch(tmp_path, local_wheel, (ro.RealObject("long_box", "box", "pkg", (OBJ_MEMBER,), 0.10),
                                   ro.RealObject("ball", "toy", "pkg", (STL_MEMBER,), 0.08)))
    rep = cgrasp_real.run_real_eval(random_bundle, directions=2, per_family=1, real_dir=tmp_path / "set",
                                    preview=tmp_path / "grid.png", progress=False)
    real, procedural, seen = (rep["sets"][k] for k in ("real", "procedural", "training_families"))
    assert list(real["objects"]) == ["long_box", "ball"] and len(procedural["objects"]) == 3
    assert real["overall"]["grasps"] == 2 * 2 * 2 and procedural["overall"]["grasps"] == 3 * 2 * 2
    # one unseen instance of every family CGrasp was trained on, none of the held-out ones
    from service.procedural.objects import DEFAULT_TEST_FAMILIES, list_objects
    trained = {s.family for s in list_objects(40, seed=0)} - set(DEFAULT_TEST_FAMILIES)
    categories = [r["category"] for r in seen["objects"].values()]
    assert sorted(categories) == sorted(trained) and seen["overall"]["grasps"] == len(trained) * 2 * 2
    for s in (real, procedural, seen):
        o = s["overall"]
        assert 0.0 <= o["contact_ratio"] <= 1.0 and 0.0 <= o["touching"] <= 1.0 and o["diversity_cm"] > 0
        assert o["direction_error"]["n"] == o["grasps"]
    assert real["objects"]["ball"]["grasps"] == 4
    table = cgrasp_real.format_real_tables(rep)
    assert "| real | long_box | box |" in table and "training families, unseen instances" in table
    assert (tmp_path / "grid.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
