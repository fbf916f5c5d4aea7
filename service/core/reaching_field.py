"""ReachingField: from which directions can an arm reach an object on a receptacle, and how likely is each.

Rays leave the object's bounding-box centre along a spherical grid; four filters prune the ones a person could not
use, and the survivors are weighted by object height (CWGrasp, 3DV 2025, §3.1 and supplementary; numbers from the
reference implementation, see ``shared/research/reachingfield.md``):

1. **arm direction** — the ray from the centre must not hit the receptacle or an obstacle (any distance);
2. **body orientation** — its horizontal projection, cast from the centre, must be free; if *every* projection is
   blocked (an object in a drawer) this filter is skipped;
3. **standing place** — downward rays from 0.60, 0.95, 1.30, 1.65 and 2.00 m along the horizontal projection, at
   the centre's height, must hit nothing (the floor is not an obstacle);
4. **wiggle room** — the projection rotated by 10 angles from 0° to 30° (clockwise seen from +z for the right hand,
   counter-clockwise for the left) must pass checks 2 and 3 at every angle.

Weights are p ∝ exp(−1/(s·a)), a = angle to the nearer vertical half-axis, s = −1 for upward rays when the centre
is below 0.7 m and for non-upward rays when it is at or above 0.7 m, else s = +1.

Where this departs from the reference (errors instead of crashes, no NaN, the drawer fallback, bounded weights, one
Embree scene per receptacle with batched casts), and the volumetric checks beyond the paper
(``checks="volumetric"``: an arm capsule and body cylinders with python-fcl): ``docs/decisions/reaching-field.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from service.core.errors import Unreachable
from service.core.geometry.scene import REGION_CELL_M, ObstacleScene

Hand = Literal["right", "left"]
GridKind = Literal["sphere", "fibonacci"]
Checks = Literal["rays", "volumetric"]

DOWN = np.array([0.0, 0.0, -1.0])
# of the filters' behaviour: part of the keys of stored reachability verdicts (a submission check a restarted API
# finds on disk), so bump it when a change can turn a reachable scene unreachable
REACHING_FIELD_VERSION = 1


@dataclass(frozen=True)
class ReachingFieldConfig:
    """Numbers of the method; the defaults are the reference implementation's."""

    grid: GridKind = "sphere"
    grid_size: int = 762  # only for the Fibonacci grid; the sphere grid is always 2 + 19 x 40 = 762 directions
    checks: Checks = "rays"
    standing_distances_m: tuple[float, ...] = (0.60, 0.95, 1.30, 1.65, 2.00)
    wiggle_steps: int = 10
    wiggle_max_deg: float = 30.0
    height_threshold_m: float = 0.7
    min_vertical_angle_rad: float = math.pi / 20
    body_radius_m: float = 0.25
    body_height_m: float = 1.7
    arm_radius_m: float = 0.06
    arm_span_m: tuple[float, float] = (0.1, 0.7)
    fuse_casts: bool = True


@dataclass
class ReachingField:
    """The surviving reaching directions of one object, their floor projections and probabilities."""

    directions: np.ndarray  # (K, 3) unit vectors from the object centre towards the hand
    horizontal_directions: np.ndarray  # (K, 3) unit floor projections (z = 0)
    probabilities: np.ndarray  # (K,), sums to 1
    centre: np.ndarray  # (3,) bounding-box centre of the posed object
    hand: Hand
    stats: dict = field(default_factory=dict)

    def sample(self, num_samples: int, seed: int | None = None) -> tuple[np.ndarray, int]:
        """Draw ``num_samples`` indices with replacement, p-weighted; returns them and the seed used."""
        if seed is None:
            seed = int(np.random.SeedSequence().entropy % (2**63))
        rng = np.random.default_rng(seed)
        idx = rng.choice(len(self.probabilities), size=num_samples, replace=True, p=self.probabilities)
        return idx, seed


def sphere_grid() -> np.ndarray:
    """The reference's grid: Open3D's UV sphere at resolution 20 — the poles, then 19 rings of 40 (762 x 3)."""
    res = 20
    dirs = [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])]
    for i in range(1, res):
        theta = i * math.pi / res
        phi = np.arange(2 * res) * (math.pi / res)
        ring = np.stack([math.sin(theta) * np.cos(phi), math.sin(theta) * np.sin(phi),
                         np.full(2 * res, math.cos(theta))], axis=1)
        ring[np.abs(ring) < 1e-12] = 0.0  # the 90° ring is exactly horizontal
        dirs.extend(ring)
    return np.asarray(dirs)


def fibonacci_grid(n: int) -> np.ndarray:
    """``n`` near-uniform unit directions on the sphere (golden-angle spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def object_centre(vertices: np.ndarray) -> np.ndarray:
    """Axis-aligned bounding-box centre, as the reference uses (not the vertex mean)."""
    v = np.asarray(vertices, dtype=np.float64)
    return 0.5 * (v.min(axis=0) + v.max(axis=0))


def rotate_about_z(vectors: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by each angle (radians, counter-clockwise seen from +z): result (..., A, 3)."""
    c, s = np.cos(angles), np.sin(angles)
    x, y, z = vectors[..., 0:1], vectors[..., 1:2], vectors[..., 2:3]
    return np.stack([x * c - y * s, x * s + y * c, np.broadcast_to(z, (*x.shape[:-1], len(angles)))], axis=-1)


def wiggle_angles(hand: Hand, config: ReachingFieldConfig) -> np.ndarray:
    """Counter-clockwise angles of the wiggle check: 0..−30° (clockwise) for the right hand, 0..+30° for the left."""
    sign = -1.0 if hand == "right" else 1.0
    return sign * np.linspace(0.0, math.radians(config.wiggle_max_deg), config.wiggle_steps)


def height_weights(directions: np.ndarray, centre_z: float, config: ReachingFieldConfig) -> np.ndarray:
    """Probabilities p ∝ exp(−1/(s·a)) of eq. (reaching_field), normalised in log space."""
    dz = directions[:, 2].copy()
    dz[np.abs(dz) < 1e-9] = 0.0
    upward = dz > 0.0
    a = np.maximum(np.arccos(np.clip(np.abs(dz), 0.0, 1.0)), config.min_vertical_angle_rad)
    low = centre_z < config.height_threshold_m
    s = np.where(upward == low, -1.0, 1.0)
    log_w = -1.0 / (s * a)
    w = np.exp(log_w - log_w.max())
    return w / w.sum()


def volumetric_region(centre: np.ndarray, config: ReachingFieldConfig) -> tuple[tuple[np.ndarray, np.ndarray], str]:
    """A box holding every shape the volumetric checks test for an object centred anywhere in ``centre``'s lattice
    cell (arm capsules, body cylinders at the standing places, wiggled), and the cell's name; the scene's parts
    outside it cannot block them."""
    cell = np.round(np.asarray(centre, dtype=np.float64) / REGION_CELL_M) * REGION_CELL_M + 0.0  # (no -0.0)
    arm = config.arm_span_m[1] + config.arm_radius_m
    reach = max(max(config.standing_distances_m) + config.body_radius_m, arm) + REGION_CELL_M
    lo = np.array([cell[0] - reach, cell[1] - reach, min(0.0, cell[2] - arm - REGION_CELL_M)]) - 0.01
    hi = np.array([cell[0] + reach, cell[1] + reach, max(config.body_height_m, cell[2] + arm + REGION_CELL_M)]) + 0.01
    return (lo, hi), "{:.2f},{:.2f},{:.2f}".format(*cell)


class _Casts:
    """Collects ray groups and casts them in one batch (or one cast per group, reference style)."""

    def __init__(self, scene: ObstacleScene, fuse: bool) -> None:
        self.scene, self.fuse = scene, fuse
        self.groups: list[tuple[np.ndarray, np.ndarray]] = []
        self.rays = 0
        self.casts = 0

    def add(self, origins: np.ndarray, directions: np.ndarray) -> int:
        directions = directions.reshape(-1, 3)
        origins = np.broadcast_to(origins, directions.shape) if origins.ndim == 1 else origins.reshape(-1, 3)
        self.groups.append((origins, directions))
        return len(self.groups) - 1

    def run(self) -> list[np.ndarray]:
        """Free masks, one per group in the order added."""
        if not self.groups:
            return []
        self.rays += sum(len(d) for _, d in self.groups)
        if self.fuse:
            o = np.concatenate([g[0] for g in self.groups])
            d = np.concatenate([g[1] for g in self.groups])
            free = self.scene.caster.free(o, d)
            self.casts += 1
            out, start = [], 0
            for _, dg in self.groups:
                out.append(free[start:start + len(dg)])
                start += len(dg)
        else:
            out = [self.scene.caster.free(o, d) for o, d in self.groups]
            self.casts += len(self.groups)
        self.groups = []
        return out


def compute_reaching_field(object_vertices: np.ndarray, scene: ObstacleScene, hand: Hand = "right",
                           config: ReachingFieldConfig = ReachingFieldConfig()) -> ReachingField:
    """Run filters 1–4 and the height weighting for a posed object among the obstacles of ``scene``."""
    if hand not in ("right", "left"):
        raise ValueError(f"hand must be 'right' or 'left', got {hand!r}")
    centre = object_centre(object_vertices)
    grid = sphere_grid() if config.grid == "sphere" else fibonacci_grid(config.grid_size)
    counts: dict[str, int] = {"grid": len(grid)}
    volumetric = config.checks == "volumetric"
    casts = _Casts(scene, config.fuse_casts)
    collision_tests = 0

    # Filter 1: the arm's 3D ray.
    if volumetric:
        region, cell = volumetric_region(centre, config)
        collider = scene.collider_near(region, cell_key=cell)
    if volumetric:
        lo, hi = config.arm_span_m
        blocked = collider.capsules(centre + lo * grid, centre + hi * grid, config.arm_radius_m)
        collision_tests += len(grid)
        free1 = ~blocked
    else:
        casts.add(centre, grid)
        (free1,) = casts.run()
    dirs = grid[free1]
    counts["arm_direction"] = len(dirs)
    if not len(dirs):
        raise Unreachable("arm_direction", counts)

    # Horizontal projection; near-vertical rays have no body orientation and are dropped.
    horiz = dirs.copy()
    horiz[:, 2] = 0.0
    norm = np.linalg.norm(horiz, axis=1)
    keep = norm > 1e-6
    dirs, horiz = dirs[keep], horiz[keep] / norm[keep, None]
    counts["horizontal_projection"] = len(dirs)
    if not len(dirs):
        raise Unreachable("horizontal_projection", counts)

    # Rays depend only on the horizontal projection: cast each distinct projection once.
    if config.fuse_casts:
        uniq, inverse = np.unique(np.round(horiz, 9), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        uniq = uniq / np.linalg.norm(uniq, axis=1, keepdims=True)
    else:
        uniq, inverse = horiz, np.arange(len(horiz))

    angles = wiggle_angles(hand, config)
    rotated = rotate_about_z(uniq, angles)  # (U, A, 3), angle 0 = the projection itself
    dist = np.asarray(config.standing_distances_m)
    stands = centre + rotated[:, :, None, :] * dist[None, None, :, None]  # (U, A, D, 3) at the centre's height

    # Filter 2 and the horizontal wiggle checks: line of sight from the centre along each rotated projection.
    if config.fuse_casts:
        g_h = casts.add(centre, rotated)
    else:  # the reference: filter 2 alone, then one cast per wiggle angle (angle 0 repeats filter 2)
        casts.add(centre, rotated[:, 0])
        g_h = [casts.add(centre, rotated[:, a]) for a in range(len(angles))]
    # Filters 3 and 4: standing places below the centre height (rays), or a body-sized cylinder (volumetric).
    if volumetric:
        blocked = collider.vertical_cylinders(stands[..., :2].reshape(-1, 2), config.body_radius_m,
                                                    0.0, config.body_height_m)
        collision_tests += blocked.size
        stand_free = ~blocked.reshape(stands.shape[:3])
    else:
        g_v = casts.add(stands.reshape(-1, 3), np.broadcast_to(DOWN, (stands[..., 0].size, 3)))
    results = casts.run()
    if config.fuse_casts:
        hor_free = results[g_h].reshape(len(uniq), len(angles))
    else:
        hor_free = np.stack([results[g] for g in g_h], axis=1)
    if not volumetric:
        stand_free = results[g_v].reshape(stands.shape[:3])

    hor_free, stand_free = hor_free[inverse], stand_free[inverse]
    body_free = hor_free[:, 0]
    fallback = not body_free.any()
    if not fallback:
        sel = body_free
        dirs, horiz, hor_free, stand_free = dirs[sel], horiz[sel], hor_free[sel], stand_free[sel]
    counts["body_orientation"] = len(dirs)

    standing_ok = stand_free[:, 0, :].all(axis=1)
    counts["standing_place"] = int(standing_ok.sum())
    if not standing_ok.any():
        raise Unreachable("standing_place", counts)
    wiggle_ok = stand_free.all(axis=(1, 2))
    if not fallback:
        wiggle_ok &= hor_free.all(axis=1)
    counts["wiggle_room"] = int(wiggle_ok.sum())
    if not wiggle_ok.any():
        raise Unreachable("wiggle_room", counts)
    dirs, horiz = dirs[wiggle_ok], horiz[wiggle_ok]

    probs = height_weights(dirs, float(centre[2]), config)
    stats = {
        "counts": counts,
        "body_orientation_fallback": fallback,
        "rays_cast": casts.rays,
        "ray_casts": casts.casts,
        "collision_tests": collision_tests,
        "grid": config.grid,
        "checks": config.checks,
        "hand": hand,
        "object_centre": centre.tolist(),
        "height_band": "low" if centre[2] < config.height_threshold_m else "high",
    }
    return ReachingField(directions=dirs, horizontal_directions=horiz, probabilities=probs, centre=centre,
                         hand=hand, stats=stats)
