"""A second worker (or a restarted one) finds a whole-body run's structures in the disk cache: the receptacle grid
near the object, the scene's parts and its exact distances, the prepared object, its contact grid and plane grids;
loaded, they are the same arrays and answer the same as what the first worker built."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from service.core.cache import DiskCache, LRUCache
from service.core.grasp.object import prepare_object
from service.core.wholebody.scene_data import exact_scene_sdf, object_grid, scene_data
from service.procedural import scenes


def structures(bundle, cup, shelf):
    sd = scene_data(bundle, cup, shelf, [])
    obj, _ = prepare_object(bundle, cup)
    return {"receptacle grid": sd.field, "exact": exact_scene_sdf(bundle, sd.scene), "parts": sd.scene._parts,
            "object grid": object_grid(bundle, cup), "plane grid": obj.plane_distance("right"), "object": obj}


def test_a_second_worker_loads_what_the_first_built(bundle, tmp_path):
    store = DiskCache(tmp_path)

    def worker():  # the shipped models, with its own in-memory caches and the shared folder
        return dataclasses.replace(bundle, derived=LRUCache(64), scene_cache=LRUCache(4), disk_cache=store)

    cup = scenes.place(scenes.cup(radius=0.031), 0.0, -0.05, 0.9)  # a mesh no other test uses
    shelf = scenes.shelf_unit(width=0.7)
    first = structures(worker(), cup, shelf)
    assert store.misses == 6 and store.hits == 0
    assert len(list(tmp_path.rglob("*.npz"))) == 6
    second = structures(worker(), cup, shelf)
    assert store.misses == 6 and store.hits == 6 and store.failures == 0
    assert all(np.array_equal(a, b) for a, b in zip(first["parts"], second["parts"], strict=True))

    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.5, -0.4, 0.0], [0.5, 0.4, 1.9], (2000, 3))
    for name in ("receptacle grid", "object grid"):
        assert np.array_equal(first[name].values_zyx, second[name].values_zyx), name
        t = torch.as_tensor(pts)
        assert torch.equal(first[name](t), second[name](t)), name
    assert np.array_equal(first["exact"].signed_distance(pts), second["exact"].signed_distance(pts))
    net = rng.uniform(-0.1, 0.1, (500, 3)).astype(np.float32)
    a, b = first["plane grid"], second["plane grid"]
    assert all(np.array_equal(x, y) for x, y in zip(a.to_arrays().values(), b.to_arrays().values(), strict=True))
    (plane_a, n_a), (plane_b, n_b) = a(torch.as_tensor(net)), b(torch.as_tensor(net))
    assert torch.equal(plane_a, plane_b) and torch.equal(n_a, n_b)

    built, loaded = first["object"], second["object"]
    assert loaded is not built and loaded.sdf_report == built.sdf_report
    world = rng.uniform(cup.bounds[0] - 0.02, cup.bounds[1] + 0.02, (3000, 3))
    assert np.array_equal(loaded.signed_distance(world), built.signed_distance(world))
    assert np.array_equal(loaded.unsigned_distance(world, max_distance=0.01), built.unsigned_distance(world,
                                                                                                      max_distance=0.01))
    for side in ("right", "left"):
        assert np.array_equal(loaded.bps[side], built.bps[side]) and np.array_equal(loaded.points[side],
                                                                                    built.points[side])
        assert np.array_equal(loaded.point_distance(net, side), built.point_distance(net, side))
