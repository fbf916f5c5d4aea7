"""Building blocks of the procedural object families: seeded draws, primitives, turned and swept solids.

Every block returns a manifold3d solid (closed, consistently wound 2-manifold) in metres; the families combine them
with manifold3d's booleans. Sweeps bend a refined cylinder along a path with parallel-transport frames, so a tube
is watertight by construction; callers keep bend radii above the tube radius so the warp never folds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import manifold3d as mf
import numpy as np

SEGMENTS = 48


def uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """One float uniformly in [lo, hi)."""
    return float(rng.uniform(lo, hi))


def pick(rng: np.random.Generator, options: Sequence[str], weights: Sequence[float] | None = None) -> str:
    """One of ``options`` (with relative ``weights`` when given)."""
    p = None if weights is None else np.asarray(weights, dtype=np.float64) / float(np.sum(weights))
    return str(options[int(rng.choice(len(options), p=p))])


def revolve(profile: Sequence[tuple[float, float]], segments: int = SEGMENTS) -> mf.Manifold:
    """Revolve a closed (r, z) profile (counter-clockwise, r ≥ 0) about the z axis."""
    pts = np.asarray(profile, dtype=np.float64)
    area = 0.5 * np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    if area < 0:
        pts = pts[::-1]
    return mf.Manifold.revolve(mf.CrossSection([pts]), segments)


def arc(cx: float, cy: float, rx: float, ry: float, a0: float, a1: float, n: int = 16) -> list[tuple[float, float]]:
    """``n`` points on an elliptical arc from angle ``a0`` to ``a1``."""
    t = np.linspace(a0, a1, n)
    return [(cx + rx * np.cos(a), cy + ry * np.sin(a)) for a in t]


def cylinder(h: float, r: float, r_top: float | None = None) -> mf.Manifold:
    """A z-axis cylinder (a cone frustum with ``r_top``) centred at the origin."""
    return mf.Manifold.cylinder(h, r, r if r_top is None else r_top, SEGMENTS, True)


def box(x: float, y: float, z: float) -> mf.Manifold:
    """An axis-aligned box centred at the origin."""
    return mf.Manifold.cube([x, y, z], True)


def sphere(r: float) -> mf.Manifold:
    """A sphere of radius ``r`` at the origin."""
    return mf.Manifold.sphere(r, SEGMENTS)


def torus(major: float, minor: float, degrees: float = 360.0) -> mf.Manifold:
    """A z-axis torus (or a ``degrees`` sector of one) at the origin."""
    circle = mf.CrossSection.circle(minor, 24).translate([major, 0.0])
    return mf.Manifold.revolve(circle, SEGMENTS, degrees)


def random_rotation_degrees(rng: np.random.Generator) -> list[float]:
    """Three Euler angles in degrees, uniform in [0, 360)."""
    return [float(a) for a in rng.uniform(0, 360, 3)]


def ellipsoid(a: float, b: float, c: float) -> mf.Manifold:
    """An axis-aligned ellipsoid with semi-axes (a, b, c) at the origin."""
    return mf.Manifold.sphere(1.0, SEGMENTS).scale([a, b, c])


def capsule(p: Sequence[float], q: Sequence[float], r: float, r_q: float | None = None) -> mf.Manifold:
    """The hull of a sphere of radius ``r`` at ``p`` and one of ``r_q`` (default ``r``) at ``q``."""
    a = sphere(r).translate([float(x) for x in p])
    b = sphere(r if r_q is None else r_q).translate([float(x) for x in q])
    return mf.Manifold.batch_hull([a, b])


def rounded_box(x: float, y: float, z: float, r: float) -> mf.Manifold:
    """A box centred at the origin with every edge rounded by radius ``r`` (hull of eight corner spheres)."""
    r = min(r, 0.49 * min(x, y, z))
    segments = int(np.clip(2 * np.pi * r / 0.002, 12, SEGMENTS))  # facets of about 2 mm
    corners = [mf.Manifold.sphere(r, segments).translate([sx * (x / 2 - r), sy * (y / 2 - r), sz * (z / 2 - r)])
               for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    return mf.Manifold.batch_hull(corners)


def rounded_rect_slab(x: float, y: float, t: float, r: float) -> mf.Manifold:
    """A slab of thickness ``t`` (z) whose x × y outline has corners rounded by ``r``; centred at the origin."""
    r = min(r, 0.49 * min(x, y))
    outline = mf.CrossSection.square([x - 2 * r, y - 2 * r], True).offset(r, mf.JoinType.Round, 2.0, SEGMENTS)
    return mf.Manifold.extrude(outline, t).translate([0.0, 0.0, -t / 2])


def smooth_curve(knots_t: Sequence[float], knots_v: Sequence[float], n: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A smooth, overshoot-free curve (PCHIP) through the knots, sampled at ``n`` points: (t, v)."""
    from scipy.interpolate import PchipInterpolator

    t = np.linspace(float(knots_t[0]), float(knots_t[-1]), n)
    return t, PchipInterpolator(np.asarray(knots_t, float), np.asarray(knots_v, float))(t)


def turned_solid(r: np.ndarray, z: np.ndarray, segments: int = SEGMENTS) -> mf.Manifold:
    """The solid of revolution under the radius curve r(z) (z increasing), closed by the axis at both ends."""
    pts = [(0.0, float(z[0]))] + [(max(float(a), 0.0), float(b)) for a, b in zip(r, z, strict=True)]
    pts.append((0.0, float(z[-1])))
    return revolve(pts, segments)


def vessel(r: np.ndarray, z: np.ndarray, wall: float, base: float, segments: int = SEGMENTS) -> mf.Manifold:
    """An open-topped vessel whose outside is the radius curve r(z) (z from 0 up): the turned solid less a cavity
    ``wall`` in from the sides and ``base`` up from the bottom (a true offset, so bowls keep their wall)."""
    top = float(z[-1])
    outline = [(float(a), float(b)) for a, b in zip(r, z, strict=True)]
    outline.append((float(r[-1]), top + 4 * wall))  # run the side on up, so the offset cavity opens the top
    right = [(max(a, 1e-4), b) for a, b in outline]
    full = mf.CrossSection([np.asarray(right + [(-a, b) for a, b in right[::-1]])])
    cavity = full.offset(-wall, mf.JoinType.Round, 2.0, SEGMENTS)
    cavity = cavity ^ mf.CrossSection.square([4 * float(np.max(r)) + 1.0, top + 1.0]).translate(
        [-2 * float(np.max(r)) - 0.5, base])
    half = mf.CrossSection.square([float(np.max(r)) + 1.0, top - float(z[0])]).translate([0.0, float(z[0])])
    section = (full ^ half) - cavity
    return mf.Manifold.revolve(section, segments)


def _frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Arc length, unit tangents and parallel-transported normals/binormals (N × B = T) along a polyline."""
    seg = np.diff(points, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    t = np.gradient(points, s, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n = np.empty_like(t)
    n[0] = ref - t[0] * (ref @ t[0])
    n[0] /= np.linalg.norm(n[0])
    for i in range(1, len(t)):
        v = n[i - 1] - t[i] * (n[i - 1] @ t[i])
        n[i] = v / np.linalg.norm(v)
    return s, t, n, np.cross(t, n)


def sweep(points: np.ndarray, radius: float | Callable[[np.ndarray], np.ndarray], aspect: float = 1.0,
          section: str = "circle", vertices: int = 6000) -> mf.Manifold:
    """A solid tube along the polyline ``points`` [K, 3] (dense and smooth), with an elliptical (``aspect`` =
    width/height along the binormal) or rounded-square ``section`` whose radius may vary with the fraction of
    length (``radius(u)``, u ∈ [0, 1]); flat end caps; about ``vertices`` vertices on an even grid. Bend radii
    must stay above the tube radius."""
    pts = np.asarray(points, dtype=np.float64)
    s, _, n, b = _frames(pts)
    length = float(s[-1])
    r0 = float(np.max(radius(np.linspace(0, 1, 64)))) if callable(radius) else float(radius)
    spacing = np.sqrt(np.pi * r0 * (1 + aspect) * length / vertices)
    m = max(16, int(np.ceil(np.pi * r0 * (1 + aspect) / spacing)))
    k = max(2, int(np.ceil(length / spacing)) + 1)
    theta = np.linspace(0.0, 2 * np.pi, m, endpoint=False)
    cx, cy = np.cos(theta), np.sin(theta)
    if section == "square":  # a rounded square: a superellipse of exponent 0.3
        cx, cy = np.sign(cx) * np.abs(cx) ** 0.3, np.sign(cy) * np.abs(cy) ** 0.3
    u = np.linspace(0.0, length, k)
    rad = radius(u / length) if callable(radius) else np.full(k, float(radius))
    at = [np.stack([np.interp(u, s, arr[:, i]) for i in range(3)], 1) for arr in (pts, n, b)]
    rings = (at[0][:, None, :] + rad[:, None, None] * (cx[None, :, None] * at[1][:, None, :]
                                                       + aspect * cy[None, :, None] * at[2][:, None, :]))
    verts = np.concatenate([rings.reshape(-1, 3), at[0][:1], at[0][-1:]])
    j, jn = np.arange(m), (np.arange(m) + 1) % m
    faces = []
    for i in range(k - 1):
        a, an, c, cn = i * m + j, i * m + jn, (i + 1) * m + j, (i + 1) * m + jn
        faces += [np.column_stack([a, an, cn]), np.column_stack([a, cn, c])]
    first, last = k * m, k * m + 1
    faces += [np.column_stack([np.full(m, first), jn, j]), np.column_stack([np.full(m, last), (k - 1) * m + j,
                                                                           (k - 1) * m + jn])]
    tri = np.concatenate(faces)
    v = verts[tri]
    if np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() < 0:  # signed volume: wind outwards
        tri = tri[:, ::-1]
    return mf.Manifold(mf.Mesh64(vert_properties=np.ascontiguousarray(verts),
                                 tri_verts=np.ascontiguousarray(tri, dtype=np.uint64)))


def polyline(kind: str, size: float, rng: np.random.Generator, n: int = 160) -> np.ndarray:
    """A smooth planar or helical path of overall size ``size`` (m) in the xz plane: ``straight``, ``arc`` (a bend
    of 60–300°), ``l_bend``, ``s_bend``, ``u_bend`` (a handle's U), ``helix`` (a coil about z)."""
    if kind == "straight":
        z = np.linspace(-size / 2, size / 2, n)
        return np.stack([np.zeros(n), np.zeros(n), z], 1)
    if kind == "arc":
        sweep_deg = uniform(rng, 60.0, 300.0)
        rad = size / 2 / max(np.sin(np.radians(min(sweep_deg, 180.0)) / 2), 0.5)
        a = np.radians(np.linspace(-sweep_deg / 2, sweep_deg / 2, n))
        return np.stack([rad * np.sin(a), np.zeros(n), rad * np.cos(a)], 1)
    if kind == "helix":
        turns = uniform(rng, 1.2, 3.0)
        rad = size * uniform(rng, 0.15, 0.3)
        a = np.linspace(0, 2 * np.pi * turns, n * 2)
        return np.stack([rad * np.cos(a), rad * np.sin(a), np.linspace(-size / 2, size / 2, n * 2)], 1)
    # piecewise: straight legs joined by circular bends of radius ``bend``
    bend = size * uniform(rng, 0.15, 0.3)
    leg_a, leg_b = size * uniform(rng, 0.2, 0.6), size * uniform(rng, 0.2, 0.6)
    turns = {"l_bend": [90.0], "s_bend": [70.0, -70.0], "u_bend": [180.0]}[kind]
    pos, heading, out = np.zeros(2), np.array([0.0, 1.0]), [np.zeros(2)]
    legs = [leg_a] + ([size * uniform(rng, 0.1, 0.3)] if kind == "s_bend" else []) + [leg_b]
    for i, leg in enumerate(legs):
        for f in np.linspace(0, 1, max(int(n * leg / size / 2), 4))[1:]:
            out.append(pos + heading * leg * f)
        pos = out[-1]
        if i < len(turns):
            ang = np.radians(turns[i])
            sgn = np.sign(ang)
            centre = pos + bend * sgn * np.array([-heading[1], heading[0]])
            rel = pos - centre
            for f in np.linspace(0, 1, 24)[1:]:
                c, s_ = np.cos(ang * f), np.sin(ang * f)
                out.append(centre + np.array([c * rel[0] - s_ * rel[1], s_ * rel[0] + c * rel[1]]))
            pos = out[-1]
            c, s_ = np.cos(ang), np.sin(ang)
            heading = np.array([c * heading[0] - s_ * heading[1], s_ * heading[0] + c * heading[1]])
    xy = np.asarray(out)
    return np.stack([xy[:, 0], np.zeros(len(xy)), xy[:, 1]], 1)
