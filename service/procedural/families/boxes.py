"""Box-like everyday things of many aspect ratios (``slab``: phones, books, remotes, cereal boxes, cartons,
boards, dominoes — down to 7.5 mm thick) and boxes with handles (``handled_box``: toolboxes, crates, bags,
cases).

Sizes are drawn per kind from the ranges of the things named; each rests in its natural pose (flat things lying
down, cereal boxes and cartons standing up). Edges are rounded a little, as made things' are.
"""

from __future__ import annotations

import manifold3d as mf
import numpy as np

from service.procedural.blocks import cylinder, pick, rounded_box, rounded_rect_slab, sweep, uniform

# kind → ((x lo, hi), (y lo, hi), (z lo, hi)) in cm, edge radius as a fraction of the smallest side
SLAB_SIZES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float], float]] = {
    "phone": ((13.5, 17.0), (6.5, 8.0), (0.75, 1.0), 0.3),
    "book": ((15.0, 25.0), (10.0, 18.0), (1.0, 5.0), 0.05),
    "cereal_box": ((19.0, 28.0), (5.0, 8.0), (25.0, 30.0), 0.03),
    "carton": ((6.5, 9.5), (6.5, 9.5), (15.0, 22.0), 0.04),
    "remote": ((14.0, 22.0), (4.0, 6.0), (1.5, 3.0), 0.35),
    "tile": ((4.0, 5.5), (2.0, 2.8), (0.8, 1.2), 0.15),
    "bar": ((10.0, 16.0), (5.0, 9.0), (0.8, 2.0), 0.12),
    "board": ((20.0, 30.0), (14.0, 22.0), (0.8, 2.0), 0.3),
    "tissue_box": ((12.0, 26.0), (10.0, 13.0), (8.0, 14.0), 0.04),
    "card_box": ((6.0, 9.0), (4.0, 6.5), (1.5, 2.5), 0.05),
    "sponge": ((7.0, 11.0), (4.5, 7.5), (1.5, 4.0), 0.2),
}
SLAB_WEIGHTS = {"phone": 1.2, "book": 1.5, "cereal_box": 1.0, "carton": 1.0, "remote": 1.0, "tile": 0.6, "bar": 0.8,
                "board": 0.8, "tissue_box": 0.6, "card_box": 0.8, "sponge": 0.7}
HANDLED_KINDS = ("toolbox", "crate", "bag", "case")


def _dims(rng: np.random.Generator, kind: str) -> tuple[float, float, float, float]:
    (x0, x1), (y0, y1), (z0, z1), edge = SLAB_SIZES[kind]
    return uniform(rng, x0, x1) / 100, uniform(rng, y0, y1) / 100, uniform(rng, z0, z1) / 100, edge


def slab_family(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """A box-like thing of one of :data:`SLAB_SIZES`' kinds: phones and boards get rounded corners, cartons a
    gable top, boards sometimes a hanging hole."""
    kind = pick(rng, list(SLAB_WEIGHTS), list(SLAB_WEIGHTS.values()))
    x, y, z, edge = _dims(rng, kind)
    r = edge * min(x, y, z)
    if kind in ("phone", "board"):
        corner = uniform(rng, 0.08, 0.18) * min(x, y)
        e = min(0.35 * z, 0.004)
        solid = mf.Manifold.batch_hull([rounded_rect_slab(x, y, z - 2 * e, corner),
                                        rounded_rect_slab(x - 2 * e, y - 2 * e, z, corner - e)])
        if kind == "board" and rng.uniform() < 0.5:
            hole = uniform(rng, 0.01, 0.018)
            solid = solid - cylinder(2 * z, hole).translate([x / 2 - 2.2 * hole - 0.01, 0.0, 0.0])
    elif kind == "carton":
        gable = uniform(rng, 0.025, 0.04)
        body = rounded_box(x, y, z, r)
        ridge = mf.Manifold.cube([x, 0.004, 0.01], True).translate([0.0, 0.0, z / 2 + gable])
        top = mf.Manifold.batch_hull([mf.Manifold.cube([x, y, 0.002], True).translate([0, 0, z / 2 - 0.001]), ridge])
        solid = body + top
    else:
        solid = rounded_box(x, y, z, max(r, 0.0008))
    return solid, {"kind": kind, "x": x, "y": y, "z": z}


def _arch(span: float, rise: float, r: float, z0: float) -> tuple[mf.Manifold, float]:
    """A round arch handle of ``span`` between its feet at height ``z0`` rising ``rise``; its feet sink 1.5 r. The
    tube radius (returned) is capped so that the arch's tightest bend stays 1.6 radii."""
    r = min(r, min(rise**2 / (span / 2), (span / 2) ** 2 / rise) / 1.6)
    a = np.linspace(0.0, np.pi, 90)
    x, z = span / 2 * np.cos(a), z0 + rise * np.sin(a)
    left = [(span / 2, z0 - 1.5 * r * (1 - f)) for f in np.linspace(0, 1, 6)[:-1]]
    right = [(-span / 2, z0 - 1.5 * r * f) for f in np.linspace(0, 1, 6)[1:]]
    xz = np.asarray(left + list(zip(x, z, strict=True))[1:] + right)
    return sweep(np.stack([xz[:, 0], np.zeros(len(xz)), xz[:, 1]], 1), r, 1.0, vertices=2500), r


def handled_box_family(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """A box with a handle: a toolbox (arch on the lid), an open crate (hand slots through its ends), a bag
    (tapered body, tall arch), a case (a short grip on its top)."""
    kind = pick(rng, HANDLED_KINDS)
    x, y, z = uniform(rng, 0.12, 0.26), uniform(rng, 0.07, 0.16), uniform(rng, 0.06, 0.16)
    r = uniform(rng, 0.006, 0.011)
    body = rounded_box(x, y, z, uniform(rng, 0.002, 0.012))
    params: dict = {"kind": kind, "x": x, "y": y, "z": z}
    if kind == "toolbox":
        span = min(x * uniform(rng, 0.4, 0.8), 0.16)
        arch, r = _arch(span, uniform(rng, 0.03, 0.06), r, z / 2)
        solid = body + arch
    elif kind == "crate":
        wall, z = uniform(rng, 0.005, 0.009), max(z, 0.08)
        slot_w, slot_h = min(uniform(rng, 0.06, 0.1), 0.7 * y), uniform(rng, 0.02, 0.03)
        body = rounded_box(x, y, z, 0.003) - mf.Manifold.cube([x - 2 * wall, y - 2 * wall, z], True).translate(
            [0.0, 0.0, wall])
        slot = rounded_box(x + 0.02, slot_w, slot_h, 0.5 * slot_h - 1e-4).translate([0.0, 0.0, z / 2 - 0.015 - slot_h])
        solid = body - slot
        params.update(z=z, wall=wall, slot_width=slot_w)
    elif kind == "bag":
        base = rounded_box(x, y, 0.01, 0.004).translate([0, 0, -z / 2 + 0.005])
        top = rounded_box(x * uniform(rng, 0.7, 0.9), y * uniform(rng, 0.3, 0.6), 0.01, 0.004).translate(
            [0, 0, z / 2 - 0.005])
        span = x * uniform(rng, 0.35, 0.6)
        arch, r = _arch(span, uniform(rng, 0.05, 0.1), r, z / 2)
        solid = mf.Manifold.batch_hull([base, top]) + arch
    else:
        y = min(y, 0.1)
        body = rounded_box(x, y, z, uniform(rng, 0.004, 0.012))
        span = uniform(rng, 0.08, 0.12)
        arch, r = _arch(min(span, 0.8 * x), uniform(rng, 0.02, 0.03), r, z / 2)
        solid = body + arch
        params["y"] = y
    params["handle_radius"] = r
    return solid, params
