"""Objects assembled from parts by union: hand tools (``tool``: a head on a shaft), toy figures (``figurine``:
animals and stacked toys of ellipsoids and capsules) and random unions of convex parts (``convex_union``, the shape
a convex decomposition of an irregular object has).

Every part overlaps the parts before it by construction, so each union is one solid.
"""

from __future__ import annotations

import manifold3d as mf
import numpy as np

from service.procedural.blocks import (
    capsule,
    cylinder,
    ellipsoid,
    pick,
    random_rotation_degrees,
    rounded_box,
    rounded_rect_slab,
    smooth_curve,
    sphere,
    turned_solid,
    uniform,
)

TOOL_KINDS = ("screwdriver", "spatula", "brush", "mallet", "wrench", "spoon", "knife")
FIGURE_KINDS = ("quadruped", "sitting", "bird", "stack")


def _offset(base: np.ndarray, dx: float, dy: float, dz: float) -> list[float]:
    return [float(base[0] + dx), float(base[1] + dy), float(base[2] + dz)]


def _union(parts: list[mf.Manifold]) -> mf.Manifold:
    return mf.Manifold.batch_boolean(parts, mf.OpType.Add)


def _grip(rng: np.random.Generator, length: float, r: float) -> mf.Manifold:
    """A turned handle along +x from 0 to ``length``: a smooth random profile about radius ``r``."""
    knots = r * np.array([0.8, uniform(rng, 0.9, 1.1), uniform(rng, 0.85, 1.05), uniform(rng, 0.9, 1.15), 0.75])
    t, rr = smooth_curve([0.0, 0.08, 0.5, 0.85, 1.0], knots, 40)
    return turned_solid(rr, t * length).rotate([0.0, 90.0, 0.0])


def _screwdriver(rng: np.random.Generator) -> tuple[list[mf.Manifold], dict]:
    gl, gr = uniform(rng, 0.07, 0.11), uniform(rng, 0.011, 0.018)
    sl, sr = uniform(rng, 0.05, 0.14), uniform(rng, 0.0025, 0.004)
    shaft = cylinder(sl + 0.01, sr).rotate([0.0, 90.0, 0.0]).translate([gl + sl / 2 - 0.005, 0.0, 0.0])
    tip = mf.Manifold.batch_hull([sphere(sr).translate([gl + sl - 0.012, 0.0, 0.0]),
                                  mf.Manifold.cube([0.001, 2.4 * sr, 0.6 * sr], True).translate([gl + sl, 0.0, 0.0])])
    return [_grip(rng, gl, gr), shaft, tip], {"grip_length": gl, "grip_radius": gr, "shaft_length": sl}


def _spatula(rng: np.random.Generator) -> tuple[list[mf.Manifold], dict]:
    hl, hr = uniform(rng, 0.1, 0.15), uniform(rng, 0.008, 0.012)
    bl, bw, bt = uniform(rng, 0.06, 0.1), uniform(rng, 0.05, 0.08), uniform(rng, 0.0025, 0.004)
    neck = uniform(rng, 0.02, 0.05)
    handle = capsule([0.0, 0.0, 0.0], [hl, 0.0, 0.0], hr).scale([1.0, 1.0, uniform(rng, 0.5, 0.8)])
    stem = capsule([hl - 0.01, 0.0, 0.0], [hl + neck + 0.01, 0.0, 0.0], 0.004).scale([1.0, 1.0, 0.6])
    blade = rounded_rect_slab(bl, bw, bt, uniform(rng, 0.005, 0.02)).translate([hl + neck + bl / 2, 0.0, 0.0])
    return [handle, stem, blade], {"handle_length": hl, "blade_length": bl, "blade_width": bw, "blade_thickness": bt}


def _brush(rng: np.random.Generator) -> tuple[list[mf.Manifold], dict]:
    hl, hw, ht = uniform(rng, 0.1, 0.17), uniform(rng, 0.018, 0.03), uniform(rng, 0.01, 0.016)
    bl, bw, bh = uniform(rng, 0.05, 0.09), uniform(rng, 0.03, 0.055), uniform(rng, 0.012, 0.02)
    handle = rounded_box(hl, hw, ht, 0.45 * ht).translate([hl / 2, 0.0, 0.0])
    head = rounded_box(bl, bw, ht * 1.2, 0.004).translate([hl + bl / 2 - 0.01, 0.0, 0.0])
    bristles = mf.Manifold.cube([bl * 0.9, bw * 0.85, bh], True).translate([hl + bl / 2 - 0.01, 0.0,
                                                                           -ht * 0.6 - bh / 2 + 0.002])
    return [handle, head, bristles], {"handle_length": hl, "head_length": bl, "bristle_height": bh}


def _mallet(rng: np.random.Generator) -> tuple[list[mf.Manifold], dict]:
    hl, hr = uniform(rng, 0.15, 0.24), uniform(rng, 0.009, 0.015)
    dl, dr = uniform(rng, 0.07, 0.12), uniform(rng, 0.022, 0.035)
    handle = _grip(rng, hl, hr)
    head = cylinder(dl, dr).rotate([90.0, 0.0, 0.0]).translate([hl + dr * 0.8, 0.0, 0.0])
    return [handle, head], {"handle_length": hl, "head_length": dl, "head_radius": dr}


def _wrench(rng: np.random.Generator) -> tuple[list[mf.Manifold], dict]:
    length, w, t = uniform(rng, 0.12, 0.24), uniform(rng, 0.014, 0.024), uniform(rng, 0.005, 0.008)
    ro = w * uniform(rng, 1.0, 1.4)
    bar = mf.CrossSection.square([length, w], True)
    ring = mf.CrossSection.circle(ro, 40).translate([length / 2, 0.0]) - mf.CrossSection.circle(
        ro * uniform(rng, 0.45, 0.6), 6).translate([length / 2, 0.0])
    jaw = mf.CrossSection.circle(ro, 40).translate([-length / 2, 0.0])
    gap = ro * uniform(rng, 0.5, 0.7)
    jaw = jaw - mf.CrossSection.square([2 * ro, gap], True).translate([-length / 2 - ro * 0.6, 0.0])
    outline = (bar + ring + jaw).offset(-0.001, mf.JoinType.Round).offset(0.001, mf.JoinType.Round)
    return [mf.Manifold.extrude(outline, t).translate([0.0, 0.0, -t / 2])], {"length": length, "width": w,
                                                                             "thickness": t}


def _spoon(rng: np.random.Generator) -> tuple[list[mf.Manifold], dict]:
    hl, hw = uniform(rng, 0.1, 0.18), uniform(rng, 0.008, 0.014)
    a, b, depth = uniform(rng, 0.025, 0.045), uniform(rng, 0.017, 0.03), uniform(rng, 0.008, 0.015)
    wall = uniform(rng, 0.002, 0.003)
    handle = capsule([0.0, 0.0, 0.0], [hl, 0.0, 0.0], hw, hw * 0.6).scale([1.0, 1.0, 0.35])
    cup = ellipsoid(a, b, depth) - ellipsoid(a - wall, b - wall, depth - wall).translate([0.0, 0.0, 0.0015])
    cup = cup - mf.Manifold.cube([3 * a, 3 * b, 2 * depth], True).translate([0.0, 0.0, depth])
    cup = cup.translate([hl + a - 0.004, 0.0, 0.003])
    return [handle, cup], {"handle_length": hl, "bowl_length": 2 * a, "bowl_width": 2 * b}


def _knife(rng: np.random.Generator) -> tuple[list[mf.Manifold], dict]:
    hl, hw, ht = uniform(rng, 0.09, 0.13), uniform(rng, 0.016, 0.024), uniform(rng, 0.012, 0.018)
    bl, bw, bt = uniform(rng, 0.08, 0.15), uniform(rng, 0.015, 0.035), uniform(rng, 0.0022, 0.003)
    handle = rounded_box(hl, ht, hw, 0.4 * ht).translate([hl / 2, 0.0, 0.0])
    outline = mf.CrossSection([np.array([[0.0, -bw / 2], [bl * 0.75, -bw / 2], [bl, bw / 2 * 0.3], [bl, bw / 2],
                                         [0.0, bw / 2]])])
    blade = mf.Manifold.extrude(outline, bt).translate([0.0, 0.0, -bt / 2]).rotate([90.0, 0.0, 0.0])
    return [handle, blade.translate([hl - 0.01, 0.0, 0.0])], {"handle_length": hl, "blade_length": bl,
                                                              "blade_width": bw}


TOOL_BUILDERS = {"screwdriver": _screwdriver, "spatula": _spatula, "brush": _brush, "mallet": _mallet,
                 "wrench": _wrench, "spoon": _spoon, "knife": _knife}


def tool_family(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """A hand tool lying on its side: a grip or handle along x with a working head at its far end."""
    kind = pick(rng, TOOL_KINDS)
    parts, params = TOOL_BUILDERS[kind](rng)
    return _union(parts), {"kind": kind, **params}


def _quadruped(rng: np.random.Generator, s: float) -> tuple[list[mf.Manifold], dict]:
    a, b, c = s * uniform(rng, 0.9, 1.3), s * uniform(rng, 0.45, 0.65), s * uniform(rng, 0.45, 0.65)
    leg_h, leg_r = s * uniform(rng, 0.3, 0.8), s * uniform(rng, 0.12, 0.2)
    z = leg_h + c * 0.6
    parts = [ellipsoid(a, b, c).translate([0.0, 0.0, z])]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(capsule([sx * a * 0.6, sy * b * 0.5, z], [sx * a * 0.6, sy * b * 0.5, leg_r], leg_r))
    hr = s * uniform(rng, 0.35, 0.55)
    head = np.array([a * 0.95, 0.0, z + c * uniform(rng, 0.5, 1.0)])
    parts.append(sphere(hr).translate(head.tolist()))
    parts.append(ellipsoid(hr * 0.6, hr * 0.45, hr * 0.4).translate(_offset(head, hr * 0.8, 0.0, -hr * 0.2)))
    ear_len = hr * (uniform(rng, 1.2, 2.0) if rng.uniform() < 0.4 else uniform(rng, 0.4, 0.6))
    for sy in (-1, 1):
        ear = ellipsoid(hr * 0.25, hr * 0.15, ear_len).rotate([sy * 15.0, -10.0, 0.0])
        parts.append(ear.translate(_offset(head, -hr * 0.2, sy * hr * 0.45, hr * 0.6 + ear_len * 0.6)))
    parts.append(capsule([-a * 0.85, 0.0, z + c * 0.2], [-a * 1.25, 0.0, z + c * uniform(rng, 0.2, 0.9)],
                         s * uniform(rng, 0.06, 0.14)))
    return parts, {"body": 2 * a, "leg_height": leg_h, "ear_length": ear_len}


def _sitting(rng: np.random.Generator, s: float) -> tuple[list[mf.Manifold], dict]:
    a, c = s * uniform(rng, 0.55, 0.75), s * uniform(rng, 0.8, 1.1)
    parts = [ellipsoid(a, a * uniform(rng, 0.8, 1.0), c).translate([0.0, 0.0, c])]
    hr = s * uniform(rng, 0.5, 0.7)
    head = np.array([0.0, 0.0, 2 * c + hr * 0.6])
    parts.append(sphere(hr).translate(head.tolist()))
    parts.append(ellipsoid(hr * 0.45, hr * 0.35, hr * 0.3).translate(_offset(head, hr * 0.85, 0.0, -hr * 0.25)))
    for sy in (-1, 1):
        parts.append(sphere(hr * 0.3).translate(_offset(head, 0.0, sy * hr * 0.75, hr * 0.65)))
        parts.append(capsule([0.0, sy * a * 0.7, c * 1.4], [a * 0.7, sy * a * 1.15, c * 0.8], s * 0.17))
        parts.append(capsule([a * 0.2, sy * a * 0.45, s * 0.2], [a * 1.3, sy * a * 0.6, s * 0.2], s * 0.2))
    return parts, {"body_height": 2 * c, "head_radius": hr}


def _bird(rng: np.random.Generator, s: float) -> tuple[list[mf.Manifold], dict]:
    a, b, c = s * uniform(rng, 0.9, 1.2), s * uniform(rng, 0.6, 0.8), s * uniform(rng, 0.5, 0.7)
    parts = [ellipsoid(a, b, c).translate([0.0, 0.0, c])]
    hr = s * uniform(rng, 0.4, 0.55)
    head = np.array([a * 0.6, 0.0, c * 1.6 + hr * 0.5])
    parts.append(sphere(hr).translate(head.tolist()))
    parts.append(ellipsoid(hr * 0.7, hr * 0.45, hr * 0.18).translate(_offset(head, hr * 1.0, 0.0, -hr * 0.2)))
    parts.append(ellipsoid(a * 0.35, b * 0.3, c * 0.3).rotate([0.0, -30.0, 0.0]).translate(
        [-a * 0.95, 0.0, c * 1.4]))
    return parts, {"body_length": 2 * a, "head_radius": hr}


def _stack(rng: np.random.Generator, s: float) -> tuple[list[mf.Manifold], dict]:
    n = int(rng.integers(2, 4))
    radii = s * np.sort(rng.uniform(0.35, 0.8, n))[::-1]
    parts, z = [], 0.0
    for r in radii:
        z += r
        parts.append(sphere(float(r)).translate([0.0, 0.0, z]))
        z += r * 0.7
    return parts, {"spheres": n, "bottom_radius": float(radii[0])}


FIGURE_BUILDERS = {"quadruped": _quadruped, "sitting": _sitting, "bird": _bird, "stack": _stack}


def figurine_family(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """A toy figure 6–22 cm: a four-legged animal (ears short or long), a sitting bear, a bird, stacked balls."""
    kind = pick(rng, FIGURE_KINDS, (0.35, 0.3, 0.25, 0.1))
    s = uniform(rng, 0.03, 0.07)
    parts, params = FIGURE_BUILDERS[kind](rng, s)
    return _union(parts), {"kind": kind, "scale": s, **params}


def _convex_part(rng: np.random.Generator, size: float, stretch: float = 1.0) -> mf.Manifold:
    """A random convex hull around the origin (axis points keep the origin inside), one axis stretched by
    ``stretch``, randomly turned."""
    axes = size * rng.uniform(0.3, 1.0, 3)
    axes[int(rng.integers(0, 3))] *= stretch
    n = int(rng.integers(6, 24))
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = np.concatenate([d * rng.uniform(0.7, 1.0, (n, 1)), np.vstack([np.eye(3), -np.eye(3)]) * 0.7]) * axes
    return mf.Manifold.hull_points(pts).rotate(random_rotation_degrees(rng))


def convex_union_family(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """2–7 random convex parts, the first maybe long (a shaft), each next one centred on a surface point of the
    union so far (so it overlaps it)."""
    k = int(rng.integers(2, 8))
    size = uniform(rng, 0.02, 0.06)
    stretch = uniform(rng, 1.5, 3.5) if rng.uniform() < 0.4 else 1.0
    shape = _convex_part(rng, size, stretch)
    for _ in range(k - 1):
        verts = np.asarray(shape.to_mesh().vert_properties)[:, :3]
        centre = verts[int(rng.integers(0, len(verts)))]
        part = _convex_part(rng, size * uniform(rng, 0.4, 1.0), uniform(rng, 1.0, 2.0))
        shape = shape + part.translate([float(x) for x in centre])
    return shape, {"parts": k, "size": size, "stretch": stretch}
