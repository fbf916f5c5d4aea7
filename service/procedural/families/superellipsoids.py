"""Superellipsoids with exponents over the whole useful range: boxes, cylinders, pucks, pillows, spheres, diamonds.

|x/a|^(2/e2) + |y/b|^(2/e2) raised to e2/e1, plus |z/c|^(2/e1), equals 1: e → 0.1 is square (a box's faces), 1 is
round, 2 is a diamond's straight facets; e1 shapes the profile up the z axis and e2 the cross-section. A refined
sphere is pushed radially onto the surface, so the mesh is closed by construction.
"""

from __future__ import annotations

import manifold3d as mf
import numpy as np

from service.procedural.blocks import pick, uniform

EXPONENT_KINDS = ("square", "round", "diamond", "free")


def _exponent(rng: np.random.Generator) -> float:
    kind = pick(rng, EXPONENT_KINDS, (0.35, 0.3, 0.15, 0.2))
    lo, hi = {"square": (0.1, 0.35), "round": (0.8, 1.2), "diamond": (1.6, 2.0), "free": (0.1, 2.0)}[kind]
    return uniform(rng, lo, hi)


def superellipsoid_family(rng: np.random.Generator) -> tuple[mf.Manifold, dict[str, float]]:
    """Semi-axes 1.5–8 cm (or a 0.5–1.5 cm flat side: pucks, tiles) and two independent random exponents."""
    a, b = uniform(rng, 0.015, 0.08), uniform(rng, 0.015, 0.06)
    c = uniform(rng, 0.005, 0.015) if rng.uniform() < 0.2 else uniform(rng, 0.015, 0.1)
    e1, e2 = _exponent(rng), _exponent(rng)

    def warp(v: np.ndarray) -> np.ndarray:
        u = v / np.linalg.norm(v, axis=1, keepdims=True)
        x, y, z = np.abs(u[:, 0]) / a, np.abs(u[:, 1]) / b, np.abs(u[:, 2]) / c
        f = (x ** (2 / e2) + y ** (2 / e2)) ** (e2 / e1) + z ** (2 / e1)
        return u * (f ** (-e1 / 2))[:, None]  # F(s·u) = s^(2/e1)·F(u) = 1

    solid = mf.Manifold.sphere(1.0, 48).refine_to_length(0.07).warp_batch(warp)
    return solid, {"a": a, "b": b, "c": c, "e1": e1, "e2": e2}
