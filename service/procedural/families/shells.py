"""Single-sided open surfaces (``open_shell``): cups, bowls, trays and sleeves with no wall thickness, and bent
sheets. They are NOT solids: they have a boundary, no inside and no volume, so a consumer must not ask for an
inside/outside test or a signed distance (the family is listed in :data:`SURFACE_FAMILIES` and its specs carry
``solid=False``).

A vessel is a lofted grid: a superellipse outline (round when its exponent is 1, a rounded rectangle near 0.15)
scaled along a profile from the centre of the bottom up to the rim; the bottom's centre is one vertex, so the only
boundary is the rim. A sheet is a rectangular grid bent about one axis and rippled a little. Every face is wound the
same way, every edge has at most two faces, and the grid spacing is even (about 3 mm), so no refinement is needed.
"""

from __future__ import annotations

import numpy as np
import trimesh

from service.procedural.blocks import pick, uniform

SURFACE_FAMILIES = frozenset({"open_shell"})
SHELL_KINDS = ("cup", "bowl", "tray", "sleeve", "sheet")
SPACING_M = 0.003


def _loft(outline: np.ndarray, rho: np.ndarray, z: np.ndarray, centre: bool) -> trimesh.Trimesh:
    """Rings ``outline * rho[k]`` at heights ``z[k]`` joined by quads; with ``centre`` a vertex at (0, 0, z[0])
    closes the first ring with a fan (the bottom), otherwise the first ring is a second boundary."""
    n = len(outline)
    rings = [np.column_stack([outline * r, np.full(n, h)]) for r, h in zip(rho, z, strict=True)]
    verts = np.concatenate(([np.array([[0.0, 0.0, float(z[0])]])] if centre else []) + rings)
    off = 1 if centre else 0
    faces = []
    j = np.arange(n)
    jn = (j + 1) % n
    if centre:
        faces.append(np.column_stack([np.zeros(n, int), off + jn, off + j]))
    for k in range(len(rings) - 1):
        a, b = off + k * n + j, off + (k + 1) * n + j
        an, bn = off + k * n + jn, off + (k + 1) * n + jn
        faces += [np.column_stack([a, an, bn]), np.column_stack([a, bn, b])]
    return trimesh.Trimesh(verts, np.concatenate(faces), process=False)


def _outline(a: float, b: float, e: float) -> np.ndarray:
    """A superellipse of half-sides (a, b) and exponent ``e``, sampled about every :data:`SPACING_M`."""
    n = max(64, int(np.pi * (a + b) / SPACING_M))
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    return np.column_stack([a * np.sign(c) * np.abs(c) ** e, b * np.sign(s) * np.abs(s) ** e])


def _profile(length: float) -> int:
    return max(8, int(length / SPACING_M))


def _vessel(rng: np.random.Generator, kind: str) -> tuple[trimesh.Trimesh, dict]:
    if kind == "tray":
        a, b, h = uniform(rng, 0.06, 0.14), uniform(rng, 0.04, 0.1), uniform(rng, 0.015, 0.06)
        e, flare = uniform(rng, 0.12, 0.3), uniform(rng, 1.0, 1.15)
    elif kind == "bowl":
        a = uniform(rng, 0.05, 0.11)
        b, h, e, flare = a, a * uniform(rng, 0.35, 0.7), 1.0, 1.0
    else:
        a = uniform(rng, 0.025, 0.045)
        b, h, e, flare = a, uniform(rng, 0.06, 0.14), 1.0, uniform(rng, 1.0, 1.4)
    outline = _outline(a, b, e)
    if kind == "bowl":
        base = uniform(rng, 0.3, 0.55)
        s = np.linspace(0.0, 1.0, _profile(h + a))
        side_rho = base + (1 - base) * np.sin(np.pi / 2 * s)
        side_z = h * (1 - np.cos(np.pi / 2 * s))
        n_bottom = _profile(a * base)
        rho = np.concatenate([np.linspace(0.0, base, n_bottom + 1)[1:-1], side_rho])
        z = np.concatenate([np.zeros(n_bottom - 1), side_z])
    else:
        n_bottom, n_side = _profile(a), _profile(h)
        rho = np.concatenate([np.linspace(0.0, 1.0, n_bottom + 1)[1:], np.linspace(1.0, flare, n_side + 1)[1:]])
        z = np.concatenate([np.zeros(n_bottom), np.linspace(0.0, h, n_side + 1)[1:]])
    return _loft(outline, rho, z, centre=True), {"kind": kind, "a": a, "b": b, "height": h, "exponent": e,
                                                 "flare": flare}


def _sleeve(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    r, h = uniform(rng, 0.015, 0.04), uniform(rng, 0.05, 0.25)
    e = 1.0 if rng.uniform() < 0.7 else uniform(rng, 0.2, 0.5)
    n = _profile(h)
    return _loft(_outline(r, r * uniform(rng, 0.7, 1.0), e), np.ones(n + 1), np.linspace(0.0, h, n + 1),
                 centre=False), {"kind": "sleeve", "radius": r, "height": h, "exponent": e}


def _sheet(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    w, length = uniform(rng, 0.06, 0.2), uniform(rng, 0.08, 0.28)
    bend = uniform(rng, 0.0, 1.5)  # radians of arc the sheet is bent through along its length
    nu, nv = _profile(length), _profile(w)
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, nu + 1), np.linspace(-0.5, 0.5, nv + 1), indexing="ij")
    ripple = uniform(rng, 0.0, 0.01) * np.sin(2 * np.pi * (uniform(rng, 0.5, 2.0) * v + uniform(rng, 0, 1)))
    if bend > 1e-3:
        rad = length / bend
        x, z = rad * np.sin(u * bend), rad * (1 - np.cos(u * bend))
    else:
        x, z = u * length, np.zeros_like(u)
    verts = np.column_stack([x.ravel(), (v * w).ravel(), (z + ripple).ravel()])
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return trimesh.Trimesh(verts, faces, process=False), {"kind": "sheet", "width": w, "length": length,
                                                          "bend": bend}


def open_shell_family(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    """A single-sided open surface 3–30 cm: a cup, bowl or tray without wall thickness, a sleeve open at both ends,
    or a bent sheet (``params['solid']`` is False)."""
    kind = pick(rng, SHELL_KINDS, (0.25, 0.2, 0.2, 0.15, 0.2))
    if kind == "sleeve":
        mesh, params = _sleeve(rng)
    elif kind == "sheet":
        mesh, params = _sheet(rng)
    else:
        mesh, params = _vessel(rng, kind)
    return mesh, {**params, "solid": False}
