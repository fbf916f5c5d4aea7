"""ReachingField on constructed scenes whose right answers are known, plus properties over random scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from trimesh.ray.ray_triangle import RayMeshIntersector as PurePythonRays

from service.core.errors import Unreachable
from service.core.geometry.scene import ObstacleScene
from service.core.reaching_field import (
    ReachingFieldConfig,
    compute_reaching_field,
    fibonacci_grid,
    height_weights,
    sphere_grid,
)
from service.procedural import scenes

EMPTY = ObstacleScene.from_meshes([])


def field_for(obj, *obstacles, hand="right", **config):
    return compute_reaching_field(obj.vertices, ObstacleScene.from_meshes(list(obstacles)), hand,
                                  ReachingFieldConfig(**config))


def azimuths_deg(directions: np.ndarray) -> np.ndarray:
    return np.round(np.degrees(np.arctan2(directions[:, 1], directions[:, 0]))) % 360


def assert_rays_free(field, *obstacles):
    """Independent check with trimesh's pure-python intersector: no returned ray hits an obstacle."""
    mesh = trimesh.util.concatenate(list(obstacles))
    hits = PurePythonRays(mesh).intersects_any(np.tile(field.centre, (len(field.directions), 1)), field.directions)
    assert not hits.any(), f"{hits.sum()} returned directions hit an obstacle"


def test_sphere_grid_is_the_references():
    g = sphere_grid()
    assert g.shape == (762, 3)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0)
    np.testing.assert_array_equal(g[0], [0, 0, 1])
    np.testing.assert_array_equal(g[1], [0, 0, -1])
    polar = np.degrees(np.arccos(np.clip(g[2:, 2], -1, 1))).reshape(19, 40)
    np.testing.assert_allclose(polar[:, 0], np.arange(1, 20) * 9.0, atol=1e-9)
    assert (g[2:].reshape(19, 40, 3)[9, :, 2] == 0).all()  # the 90° ring is exactly horizontal


def test_fibonacci_grid_is_uniform():
    g = fibonacci_grid(2000)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0)
    # equal-area bands along z hold equal counts on a uniform sphere
    counts, _ = np.histogram(g[:, 2], bins=10, range=(-1, 1))
    assert counts.min() >= 195 and counts.max() <= 205


def test_open_table_keeps_upward_and_side_rays_and_blocks_downward():
    table = scenes.table(width=1.0, depth=0.7, height=0.75)
    obj = scenes.place(scenes.cup(), 0.0, -0.2, 0.75)
    f = field_for(obj, table)
    dz = f.directions[:, 2]
    assert (dz > 0.5).sum() >= 20, "steep upward rays must survive above an open table"
    assert (np.abs(dz) < 0.2).sum() >= 10, "side rays must survive"
    assert not (dz < -0.5).any(), "steep downward rays go through the table top"
    assert_rays_free(f, table)
    assert not f.stats["body_orientation_fallback"]


def test_shelf_cubby_prunes_rays_through_back_and_sides():
    shelf = scenes.shelf_unit()
    obj = scenes.place(scenes.cup(), 0.0, -0.05, 0.90)
    f = field_for(obj, shelf)
    assert f.stats["counts"]["arm_direction"] == 128  # the reference's count on this scene
    assert len(f.directions) == 106
    # Every survivor leaves through the open front (towards −y), between the shelves and the side panels.
    assert (f.directions[:, 1] < 0).all()
    t = (-0.2 - f.centre[1]) / f.directions[:, 1]
    exit_points = f.centre + t[:, None] * f.directions
    assert (np.abs(exit_points[:, 0]) < 0.4).all()
    assert ((exit_points[:, 2] > 0.88) & (exit_points[:, 2] < 1.35)).all()
    assert_rays_free(f, shelf)


def test_drawer_uses_the_fallback_and_keeps_upward_rays():
    cabinet = scenes.drawer_cabinet()
    # inside the pulled-out drawer, below its rim: every horizontal ray hits a drawer wall
    obj = scenes.place(scenes.cup(radius=0.03, height=0.05), 0.0, -0.35, 0.42)
    f = field_for(obj, cabinet)
    assert f.stats["body_orientation_fallback"] is True
    assert len(f.directions) > 0
    assert (f.directions[:, 2] > 0).all()
    assert_rays_free(f, cabinet)


def test_drawer_fallback_does_not_prune_rays_whose_rotations_escape():
    """The reference inverts the wiggle checks in the fallback, so a rotated ray escaping through a slit in the
    drawer wall prunes its parent. The fixed logic disregards the horizontal checks in the fallback."""
    obj = scenes.place(scenes.cup(radius=0.03, height=0.05), 0.0, -0.35, 0.42)
    closed = field_for(obj, scenes.drawer_cabinet())
    # a slit in the front wall between the grid azimuths 270° and 279°: no grid ray escapes, rotated ones do
    slit_cabinet = scenes.drawer_cabinet(front_slit=(0.010, 0.026))
    slit = field_for(obj, slit_cabinet)
    assert closed.stats["body_orientation_fallback"] and slit.stats["body_orientation_fallback"]
    np.testing.assert_array_equal(slit.directions, closed.directions)
    # the scene does exercise the difference: some kept parent has a rotated horizontal ray that escapes
    caster = ObstacleScene.from_meshes([slit_cabinet]).caster
    angles = -np.radians(np.linspace(0, 30, 10))
    escapes = 0
    for h in slit.horizontal_directions:
        rot = np.stack([h[0] * np.cos(angles) - h[1] * np.sin(angles),
                        h[0] * np.sin(angles) + h[1] * np.cos(angles), np.zeros_like(angles)], axis=1)
        escapes += int(caster.free(slit.centre, rot).any())
    assert escapes > 0


def test_height_weights_put_mass_above_the_horizon_for_low_objects_and_below_for_high():
    low = field_for(scenes.place(scenes.cup(), 0, 0, 0.25))
    high = field_for(scenes.place(scenes.cup(), 0, 0, 1.45))
    mass_up_low = low.probabilities[low.directions[:, 2] > 0].sum()
    mass_up_high = high.probabilities[high.directions[:, 2] > 0].sum()
    assert mass_up_low > 0.8
    assert mass_up_high < 0.2
    assert low.stats["height_band"] == "low" and high.stats["height_band"] == "high"


def test_height_weights_match_the_reference_table():
    ring = np.array([[math.sin(math.radians(p)), 0.0, math.cos(math.radians(p))] for p in (9, 90, 171)])
    w = height_weights(ring, centre_z=0.95, config=ReachingFieldConfig())
    raw = np.array([0.00172, 1.890, 581.8])  # high object: up 9° weak, horizontal counts as downward, down 9° strong
    np.testing.assert_allclose(w, raw / raw.sum(), rtol=2e-3)
    assert np.isfinite(height_weights(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]), 0.2, ReachingFieldConfig())).all()


def _post(angle_deg: float) -> trimesh.Trimesh:
    """A tall thin post 0.4 m from the origin at the given azimuth."""
    a = math.radians(angle_deg)
    post = trimesh.creation.cylinder(radius=0.03, height=2.0)
    post.apply_translation((0.4 * math.cos(a), 0.4 * math.sin(a), 1.0))
    return post


def test_wiggle_is_clockwise_for_the_right_hand_and_counter_clockwise_for_the_left():
    obj = scenes.place(scenes.cup(), 0, 0, 0.95)
    post = _post(0.0)
    right = set(azimuths_deg(field_for(obj, post, hand="right").directions))
    left = set(azimuths_deg(field_for(obj, post, hand="left").directions))
    # A right hand rotates its projection clockwise (towards smaller azimuths): directions just counter-clockwise
    # of the post sweep into it and go; directions just clockwise of it stay. The left hand mirrors this.
    for a in (9, 18, 27):
        assert a not in right and a in left
        assert (360 - a) in right and (360 - a) not in left
    assert 90 in right and 90 in left


def test_extra_obstacles_block_like_the_receptacle():
    table = scenes.table(width=1.0, height=0.75)
    obj = scenes.place(scenes.cup(), 0.0, -0.2, 0.75)
    lid = scenes.box((0.3, 0.3, 0.01), (0.0, -0.2, 1.2))  # a board hanging above the cup
    free = field_for(obj, table)
    blocked = field_for(obj, table, lid)
    assert len(blocked.directions) < len(free.directions)
    assert not (blocked.directions[:, 2] > 0.95).any()
    assert_rays_free(blocked, table, lid)


def test_nothing_reachable_names_the_filter():
    obj = scenes.place(scenes.cup(), 0, 0, 1.0)
    closed_box = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
    closed_box.apply_translation((0, 0, 1.05))
    with pytest.raises(Unreachable) as err:
        field_for(obj, closed_box)
    assert err.value.filter_name == "arm_direction"
    # a floor-to-ceiling wall of obstacles all around the standing places
    ring = [scenes.box((0.1, 4.0, 0.9), (x, 0, 0.45)) for x in (-0.9, 0.9)]
    ring += [scenes.box((4.0, 0.1, 0.9), (0, y, 0.45)) for y in (-0.9, 0.9)]
    ring += [scenes.box((4.0, 4.0, 0.02), (0, 0, 0.5))]  # a floor slab under every standing place
    with pytest.raises(Unreachable) as err:
        field_for(obj, *ring)
    assert err.value.filter_name == "standing_place"
    assert err.value.details["counts"]["arm_direction"] > 0


def test_no_nan_where_the_reference_divides_by_zero():
    # The reference's projection plane is NaN when the centre's (x, y) lies on y = x + 1.
    obj = scenes.place(scenes.cup(), 0.0, 1.0, 0.9)
    f = field_for(obj)
    assert np.isfinite(f.directions).all() and np.isfinite(f.probabilities).all()
    assert np.isfinite(f.horizontal_directions).all()
    assert f.probabilities.sum() == pytest.approx(1.0)


def test_fused_and_reference_casting_agree():
    sc = scenes.shelf_scene("top")
    scene = ObstacleScene.from_meshes([sc.receptacle])
    a = compute_reaching_field(sc.object.vertices, scene, "left")
    b = compute_reaching_field(sc.object.vertices, scene, "left", ReachingFieldConfig(fuse_casts=False))
    np.testing.assert_array_equal(a.directions, b.directions)
    assert b.stats["ray_casts"] == 13 and b.stats["rays_cast"] == 26687  # the reference's cast structure
    assert a.stats["ray_casts"] == 2


def test_seeded_sampling():
    f = field_for(scenes.place(scenes.cup(), 0, 0, 0.9))
    a, seed_a = f.sample(32, seed=7)
    b, _ = f.sample(32, seed=7)
    c, _ = f.sample(32, seed=8)
    assert seed_a == 7
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    _, drawn = f.sample(4)
    assert isinstance(drawn, int)
    d, _ = f.sample(4, seed=drawn)
    e, _ = f.sample(4, seed=drawn)
    np.testing.assert_array_equal(d, e)


def test_volumetric_checks_refuse_a_slit_thin_rays_pass():
    # A wall with a 4 cm slit in front of the object: thin rays pass, a 12 cm forearm does not.
    obj = scenes.place(scenes.cup(radius=0.02, height=0.06), 0, 0, 0.97)
    wall = [scenes.box((0.02, 2.0, 0.98), (0.15, 0, 0.49)), scenes.box((0.02, 2.0, 1.0), (0.15, 0, 1.52)),
            scenes.box((0.02, 2.0, 2.02), (-0.15, 0, 1.01))]
    walls = [*wall, scenes.box((0.3, 0.02, 2.02), (0, 0.15, 1.01)), scenes.box((0.3, 0.02, 2.02), (0, -0.15, 1.01))]
    # closed above and below within an arm's length, so only the slit is left
    roofed = [*walls, scenes.box((0.34, 0.34, 0.02), (0, 0, 1.5)), scenes.box((0.34, 0.34, 0.02), (0, 0, 0.5))]
    rays = field_for(obj, *roofed)
    assert len(rays.directions) > 0 and (rays.directions[:, 0] > 0).all()
    with pytest.raises(Unreachable) as err:
        field_for(obj, *roofed, checks="volumetric")
    assert err.value.filter_name == "arm_direction"


def test_volumetric_standing_cylinder_sees_obstacles_above_the_object():
    # A bar at 1.2-1.4 m, 0.6-0.9 m in front: invisible to the downward rays from 0.95 m, but a person stands there.
    obj = scenes.place(scenes.cup(), 0, 0, 0.9)
    bar = scenes.box((0.3, 4.0, 0.2), (0.75, 0, 1.3))
    rays = field_for(obj, bar)
    vol = field_for(obj, bar, checks="volumetric")
    assert (np.abs(azimuths_deg(rays.directions)) < 1).any()
    assert not (azimuths_deg(vol.directions) == 0).any()


@st.composite
def box_scenes(draw):
    n = draw(st.integers(1, 4))
    boxes = []
    for _ in range(n):
        ext = draw(st.tuples(*[st.floats(0.05, 1.2)] * 3))
        c = draw(st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.0, 1.8)))
        boxes.append(scenes.box(ext, c))
    support = boxes[draw(st.integers(0, n - 1))]
    top = support.bounds[1]
    # strictly inside the support's top: a centre exactly on a face plane makes grazing rays a tie
    fx, fy = draw(st.floats(0.05, 0.95)), draw(st.floats(0.05, 0.95))
    cx = support.bounds[0][0] + fx * (top[0] - support.bounds[0][0])
    cy = support.bounds[0][1] + fy * (top[1] - support.bounds[0][1])
    obj = scenes.place(trimesh.creation.box(extents=draw(st.tuples(*[st.floats(0.03, 0.2)] * 3))), cx, cy, top[2])
    return obj, boxes, draw(st.sampled_from(["right", "left"]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(box_scenes())
def test_no_returned_direction_hits_the_receptacle_or_an_obstacle(case):
    obj, boxes, hand = case
    try:
        f = field_for(obj, *boxes, hand=hand)
    except Unreachable:
        return
    assert_rays_free(f, *boxes)
    assert np.isfinite(f.probabilities).all() and f.probabilities.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(np.linalg.norm(f.directions, axis=1), 1.0)
    np.testing.assert_allclose(f.horizontal_directions[:, 2], 0.0)


def test_capsule_rotations_take_z_onto_each_direction():
    from service.core.geometry.collision import rotations_z_to

    d = np.vstack([sphere_grid(), [[0.0, 0.0, -1.0], [1e-9, 0.0, -1.0]]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rotations_z_to(d)
    np.testing.assert_allclose(r[:, :, 2], d, atol=1e-6)
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-6)


def test_volumetric_checks_collide_only_with_the_parts_they_can_reach():
    from service.core.reaching_field import object_centre, volumetric_region

    obj = scenes.place(scenes.cup(), 0.0, -0.05, 0.90)
    shelf = scenes.shelf_unit()
    far = scenes.box((1.0, 1.0, 2.0), (12.0, 0.0, 1.0))  # a wardrobe across a large room
    config = ReachingFieldConfig(checks="volumetric")
    scene = ObstacleScene.from_meshes([shelf, far])
    alone = compute_reaching_field(obj.vertices, ObstacleScene.from_meshes([shelf]), "right", config)
    with_far = compute_reaching_field(obj.vertices, scene, "right", config)
    assert np.array_equal(with_far.directions, alone.directions) and with_far.stats["counts"] == alone.stats["counts"]
    region, _ = volumetric_region(object_centre(obj.vertices), config)
    assert len(scene.faces_near(region)) == len(shelf.faces)  # the wardrobe is not in the collision structure
    assert set(scene._colliders) == {"near:0.00,0.00,1.00"}
    furniture = ObstacleScene.from_meshes([shelf])
    compute_reaching_field(obj.vertices, furniture, "right", config)
    assert furniture.collider_near(region) is furniture.collider  # all parts: the scene's one structure
