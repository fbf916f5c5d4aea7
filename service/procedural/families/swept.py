"""Swept objects: rods, bent tubes and coils (``swept``), and the handles of doors, drawers, kettles and levers
(``handle``).

A tube is a refined cylinder bent along a smooth path with parallel-transport frames
(:func:`service.procedural.blocks.sweep`); its section is round, elliptical or a rounded square, and its radius may
taper. Every bend's radius is kept at least 1.5 tube radii, so the sweep never folds into itself.
"""

from __future__ import annotations

import manifold3d as mf
import numpy as np

from service.procedural.blocks import capsule, cylinder, pick, polyline, rounded_box, sphere, sweep, uniform

SWEPT_KINDS = ("rod", "arc", "l_bend", "s_bend", "u_bend", "helix")
HANDLE_KINDS = ("bar_pull", "u_pull", "loop", "lever", "t_handle")


def _section(rng: np.random.Generator) -> tuple[str, float]:
    section = pick(rng, ("circle", "ellipse", "square"), (0.55, 0.3, 0.15))
    return ("square" if section == "square" else "circle"), (uniform(rng, 0.5, 0.85) if section == "ellipse" else 1.0)


def swept_family(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """A rod (straight, maybe tapered), a bend (arc, L, S or U) or a coil, 10–28 cm, tube radius 4–16 mm."""
    kind = pick(rng, SWEPT_KINDS, (0.25, 0.2, 0.15, 0.15, 0.15, 0.1))
    size = uniform(rng, 0.1, 0.28)
    section, aspect = _section(rng)
    path = polyline("straight" if kind == "rod" else kind, size, rng)
    r = uniform(rng, 0.004, 0.016)
    if kind == "helix":
        coil = float(np.max(np.linalg.norm(path[:, :2], axis=1)))
        turns = float(np.abs(np.unwrap(np.arctan2(path[:, 1], path[:, 0]))[-1]) / (2 * np.pi))
        r = min(r, coil / 1.6, size / max(turns, 1.0) / 2.4)
    elif kind != "rod":
        seg = np.diff(path, axis=0)
        tang = seg / np.linalg.norm(seg, axis=1, keepdims=True)
        turn = np.arccos(np.clip(np.sum(tang[1:] * tang[:-1], axis=1), -1, 1))
        step = np.linalg.norm(seg, axis=1)[1:]
        bend = float(np.min(step[turn > 1e-6] / turn[turn > 1e-6])) if np.any(turn > 1e-6) else np.inf
        r = min(r, bend / 1.6)
    taper = uniform(rng, 0.5, 1.0) if kind == "rod" and rng.uniform() < 0.5 else 1.0
    radius = r if taper == 1.0 else (lambda u: r * (1.0 - (1.0 - taper) * u))
    return sweep(path, radius, aspect, section), {"kind": kind, "size": size, "radius": r, "aspect": aspect,
                                                  "section": section, "taper": taper}


def _bar_pull(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    length, r = uniform(rng, 0.08, 0.22), uniform(rng, 0.005, 0.011)
    post_h, span = uniform(rng, 0.02, 0.04), length * uniform(rng, 0.6, 0.9)
    rb = uniform(rng, 1.3, 2.0) * r
    bar = cylinder(length, r).rotate([0.0, 90.0, 0.0]).translate([0.0, 0.0, post_h])
    parts = [bar]
    for x in (-span / 2, span / 2):
        parts.append(cylinder(post_h, r * 0.8).translate([x, 0.0, post_h / 2]))
        parts.append(cylinder(0.004, rb).translate([x, 0.0, 0.002]))
    return mf.Manifold.batch_boolean(parts, mf.OpType.Add), {"length": length, "radius": r, "post_height": post_h}


def _u_pull(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    span, depth, r = uniform(rng, 0.08, 0.2), uniform(rng, 0.025, 0.05), uniform(rng, 0.005, 0.01)
    bend, w = min(depth * 0.6, span * 0.3), span / 2
    a = np.linspace(0, np.pi / 2, 20)[1:]
    xy = [(-w, z) for z in np.linspace(0, depth - bend, 10)]
    xy += [(-w + bend - bend * np.cos(t), depth - bend + bend * np.sin(t)) for t in a]
    xy += [(x, depth) for x in np.linspace(-w + bend, w - bend, 30)[1:]]
    xy += [(w - bend + bend * np.sin(t), depth - bend + bend * np.cos(t)) for t in a]
    xy += [(w, z) for z in np.linspace(depth - bend, 0, 10)[1:]]
    xy = np.asarray(xy)
    section, aspect = _section(rng)
    tube = sweep(np.stack([xy[:, 0], np.zeros(len(xy)), xy[:, 1]], 1), r, aspect, section)
    feet = [rounded_box(3 * r, 3 * r, 0.006, 0.002).translate([x, 0.0, 0.003]) for x in (-span / 2, span / 2)]
    return mf.Manifold.batch_boolean([tube, *feet], mf.OpType.Add), {"span": span, "depth": depth, "radius": r}


def _loop(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    size, r = uniform(rng, 0.09, 0.18), uniform(rng, 0.007, 0.014)
    deg = uniform(rng, 180.0, 260.0)
    a = np.radians(np.linspace(-deg / 2, deg / 2, 120))
    rad = size / 2
    path = np.stack([rad * np.sin(a), np.zeros(len(a)), rad * np.cos(a) * uniform(rng, 0.8, 1.2)], 1)
    tube = sweep(path, r, uniform(rng, 0.55, 0.9))
    ends = [sphere(r * 1.2).rotate([17.0, 29.0, 0.0]).translate([float(p[0]), 0.0, float(p[2])])
            for p in (path[0], path[-1])]
    return mf.Manifold.batch_boolean([tube, *ends], mf.OpType.Add), {"size": size, "radius": r, "degrees": deg}


def _lever(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    arm, r = uniform(rng, 0.08, 0.16), uniform(rng, 0.006, 0.01)
    hub_r, hub_h = uniform(rng, 0.012, 0.025), uniform(rng, 0.02, 0.04)
    drop = uniform(rng, 0.0, 0.4) * arm
    bend = max(1.8 * r, 0.02)
    pts = [np.array([0.0, 0.0, 0.0])]
    straight = arm - bend - drop * 0.3
    pts += [np.array([x, 0.0, 0.0]) for x in np.linspace(0, straight, 30)[1:]]
    if drop > 2 * bend:
        a = np.linspace(0, np.pi / 2, 16)[1:]
        pts += [np.array([straight + bend * np.sin(t), 0.0, -bend + bend * np.cos(t)]) for t in a]
        pts += [np.array([straight + bend, 0.0, z]) for z in np.linspace(-bend, -drop, 10)[1:]]
    taper = uniform(rng, 0.7, 1.0)
    tube = sweep(np.asarray(pts), lambda u: r * (1.0 - (1.0 - taper) * (1.0 - u)) * np.ones_like(u),
                 uniform(rng, 0.5, 1.0))
    hub = cylinder(hub_h, hub_r).rotate([90.0, 0.0, 0.0]).translate([0.0, hub_h / 2 - r, 0.0])
    return tube + hub, {"arm": arm, "radius": r, "hub_radius": hub_r, "drop": drop}


def _t_handle(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    bar, r = uniform(rng, 0.06, 0.14), uniform(rng, 0.007, 0.014)
    post_h, post_r = uniform(rng, 0.03, 0.1), uniform(rng, 0.005, 0.009)
    cross = capsule([-bar / 2 + r, 0.0, post_h], [bar / 2 - r, 0.0, post_h], r)
    post = cylinder(post_h, post_r).translate([0.0, 0.0, post_h / 2])
    base = cylinder(0.006, post_r * uniform(rng, 1.6, 2.6)).translate([0.0, 0.0, 0.003])
    return mf.Manifold.batch_boolean([cross, post, base], mf.OpType.Add), {"bar": bar, "radius": r,
                                                                           "post_height": post_h}


HANDLE_BUILDERS = {"bar_pull": _bar_pull, "u_pull": _u_pull, "loop": _loop, "lever": _lever, "t_handle": _t_handle}


def handle_family(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """A handle on its own: a bar pull on posts, a U pull, a kettle or bag loop, a door lever, a T handle."""
    kind = pick(rng, HANDLE_KINDS)
    solid, params = HANDLE_BUILDERS[kind](rng)
    return solid, {"kind": kind, **params}
