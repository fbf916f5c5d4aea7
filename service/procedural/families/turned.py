"""Turned (lathed) objects from random smooth profiles: bottles, vases, cans, cups, bowls, jars, fruit and knobs.

Each kind draws a few radii at a few heights and joins them with an overshoot-free spline (PCHIP), so the outline
is smooth and never crosses the axis; vessels (vases, cups, bowls) are hollowed by a true inward offset of the
outline, so their walls keep one thickness round the bends. Sizes follow the everyday objects the kinds are named
after.
"""

from __future__ import annotations

import manifold3d as mf
import numpy as np

from service.procedural.blocks import cylinder, pick, revolve, smooth_curve, turned_solid, uniform, vessel

KINDS = ("bottle", "vase", "can", "cup", "bowl", "jar", "fruit", "knob")
KIND_WEIGHTS = (0.18, 0.12, 0.12, 0.14, 0.1, 0.1, 0.16, 0.08)


def _bottle(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    h, rb = uniform(rng, 0.15, 0.3), uniform(rng, 0.025, 0.045)
    rn = max(0.009, rb * uniform(rng, 0.3, 0.5))
    body, shoulder = uniform(rng, 0.45, 0.7), uniform(rng, 0.1, 0.22)
    waist = uniform(rng, 0.8, 1.0)
    t = [0.0, 0.015, body * 0.5, body, min(body + shoulder, 0.86), 0.9, 0.905, 1.0]
    r = [rb * 0.92, rb, rb * waist, rb, rn, rn, rn + 0.002, rn + 0.002]
    tt, rr = smooth_curve(t, r, 60)
    return turned_solid(rr, tt * h), {"height": h, "body_radius": rb, "neck_radius": rn, "waist": waist}


def _vase(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    h, rmax = uniform(rng, 0.12, 0.28), uniform(rng, 0.035, 0.075)
    k = int(rng.integers(4, 7))
    t = np.linspace(0.0, 1.0, k)
    r = rmax * rng.uniform(0.35, 1.0, k)
    r[-1] = max(r[-1], 0.018)
    wall = uniform(rng, 0.003, 0.005)
    tt, rr = smooth_curve(t, r, 50)
    return vessel(rr, tt * h, wall, uniform(rng, 0.006, 0.012)), {"height": h, "max_radius": rmax, "knots": k,
                                                                   "wall": wall}


def _can(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    h, r = uniform(rng, 0.08, 0.17), uniform(rng, 0.025, 0.045)
    c = min(0.008, 0.1 * h)
    profile = [(0.0, 0.0), (r * 0.84, 0.0), (r, c), (r, h - c), (r * 0.9, h - 0.3 * c), (r * 0.91, h),
               (r * 0.86, h), (r * 0.84, h - 0.004), (0.0, h - 0.004)]
    return revolve(profile), {"height": h, "radius": r}


def _cup(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    h, r0 = uniform(rng, 0.07, 0.15), uniform(rng, 0.024, 0.04)
    r1 = r0 * uniform(rng, 1.0, 1.45)
    bulge = uniform(rng, -0.05, 0.1)
    wall = uniform(rng, 0.0025, 0.004)
    tt, rr = smooth_curve([0.0, 0.5, 1.0], [r0, (r0 + r1) / 2 * (1 + bulge), r1], 40)
    return vessel(rr, tt * h, wall, uniform(rng, 0.004, 0.009)), {"height": h, "bottom_radius": r0,
                                                                   "top_radius": r1, "wall": wall}


def _bowl(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    r = uniform(rng, 0.05, 0.11)
    h, base = r * uniform(rng, 0.35, 0.65), r * uniform(rng, 0.3, 0.55)
    s = np.linspace(0.0, 1.0, 30)
    p = uniform(rng, 0.6, 1.4)
    rr = base + (r - base) * np.sin(np.pi / 2 * s) ** p
    zz = h * (1 - np.cos(np.pi / 2 * s))
    wall = uniform(rng, 0.003, 0.006)
    return vessel(rr, zz, wall, wall), {"radius": r, "height": h, "base_radius": base, "wall": wall}


def _jar(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    h, r = uniform(rng, 0.07, 0.16), uniform(rng, 0.03, 0.055)
    rn, lid = r * uniform(rng, 0.7, 0.9), uniform(rng, 0.012, 0.03)
    sh = min(uniform(rng, 0.01, 0.025), 0.3 * h)
    body = [(0.0, 0.0), (r - 0.004, 0.0), (r, 0.004), (r, h - sh)]
    body += [(rn + (r - rn) * np.cos(np.pi / 2 * a), h - sh + sh * np.sin(np.pi / 2 * a))
             for a in np.linspace(0, 1, 8)[1:]]
    body += [(rn, h + 0.003), (0.0, h + 0.003)]
    cap = cylinder(lid, rn + 0.003).translate([0.0, 0.0, h + lid / 2])
    return revolve(body) + cap, {"height": h, "radius": r, "neck_radius": rn, "lid_height": lid}


def _fruit(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    kind = pick(rng, ("apple", "orange", "lemon", "pear", "plum"))
    rad = {"apple": (0.035, 0.045), "orange": (0.035, 0.05), "lemon": (0.028, 0.035), "pear": (0.03, 0.04),
           "plum": (0.022, 0.032)}[kind]
    big = uniform(rng, *rad)
    theta = np.linspace(0.0, np.pi, 60)  # from the top pole down
    rho = np.ones_like(theta)
    stretch = {"apple": uniform(rng, 0.85, 0.98), "orange": uniform(rng, 0.85, 0.97), "lemon": uniform(rng, 1.2, 1.4),
               "pear": uniform(rng, 1.3, 1.6), "plum": uniform(rng, 0.95, 1.15)}[kind]
    if kind == "apple":
        rho *= 1 + uniform(rng, 0.03, 0.1) * np.cos(theta)  # wider at the shoulders
        dimples = np.exp(-(theta / 0.35) ** 2) + 0.6 * np.exp(-((np.pi - theta) / 0.35) ** 2)
        rho *= 1 - uniform(rng, 0.1, 0.2) * dimples
    elif kind == "lemon":
        tip = uniform(rng, 0.1, 0.2)
        rho *= 1 + tip * (np.exp(-(theta / 0.22) ** 2) + np.exp(-((np.pi - theta) / 0.22) ** 2))
    elif kind == "pear":
        neck = uniform(rng, 0.4, 0.6)
        rho *= neck + (1 - neck) / (1 + np.exp(-(theta - 0.45 * np.pi) * 6))
    pts = [(0.0, float(rho[0] * stretch))] + [(float(p * np.sin(a)), float(p * np.cos(a) * stretch))
                                               for a, p in zip(theta[1:-1], rho[1:-1], strict=True)]
    pts.append((0.0, float(-rho[-1] * stretch)))
    solid = revolve(pts[::-1]).scale([big, big, big])
    top = float(rho[0] * stretch * big)
    if kind in ("apple", "pear"):
        stalk = cylinder(uniform(rng, 0.012, 0.02), uniform(rng, 0.0018, 0.0028))
        solid = solid + stalk.rotate([uniform(rng, -15, 15), 0.0, 0.0]).translate([0.0, 0.0, top])
    return solid, {"radius": big, "stretch": stretch, "fruit": kind}


def _knob(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    r, h = uniform(rng, 0.015, 0.04), uniform(rng, 0.015, 0.035)
    rb, skirt = r * uniform(rng, 1.0, 1.3), h * uniform(rng, 0.1, 0.3)
    taper, dome = uniform(rng, 0.8, 1.0), uniform(rng, 0.0, 0.3) * r
    profile = [(0.0, 0.0), (rb, 0.0), (rb, skirt), (r, skirt * 1.3), (r * taper, h - dome)]
    profile += [(r * taper * np.cos(a), h - dome + dome * np.sin(a) + 0.001) for a in np.linspace(0, np.pi / 2, 8)]
    solid = revolve(profile)
    if rng.uniform() < 0.5:  # a dial's pointer ridge across the top
        ridge = mf.Manifold.cube([r * taper * 1.6, r * 0.18, r * 0.3], True)
        solid = solid + ridge.translate([0.0, 0.0, h - dome * 0.5])
    return solid, {"radius": r, "height": h, "base_radius": rb}


BUILDERS = {"bottle": _bottle, "vase": _vase, "can": _can, "cup": _cup, "bowl": _bowl, "jar": _jar,
            "fruit": _fruit, "knob": _knob}


def turned_family(rng: np.random.Generator) -> tuple[mf.Manifold, dict]:
    """One turned object of a random kind (``params['kind']``, one of :data:`KINDS`)."""
    kind = pick(rng, KINDS, KIND_WEIGHTS)
    solid, params = BUILDERS[kind](rng)
    return solid, {"kind": kind, **params}
