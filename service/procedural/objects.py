"""Procedural graspable objects: seeded, parameterised families of meshes 3–30 cm across, watertight but for the
single-sided surfaces of :data:`SURFACE_FAMILIES`.

Each family is a function ``rng → (manifold3d.Manifold | trimesh.Trimesh, params)``; composite shapes (mugs with
handles, pans, hammers, toys) are built with manifold3d's booleans, which always return closed 2-manifolds, and
every solid is checked to be watertight, consistently wound and of positive volume (a surface: consistently wound,
at most two faces an edge, one piece, with a boundary; ``ObjectSpec.solid`` says which). Meshes are in metres, z-up in
the family's natural resting pose, centred at their bounding-box centre (the frame CGrasp's BPS expects), and
refined to at least :data:`MIN_VERTICES` vertices by flat edge splitting, so the BPS sampler never has to
Loop-subdivide (which would round off edges).

Splits are by instance and deterministic: an instance's seed and split depend only on (base seed, family, index),
never on how many instances are listed. Whole families (:data:`DEFAULT_TEST_FAMILIES`, after GRAB's held-out mug,
wine glass and frying pan) are reserved for testing; the other families' instances go 80/10/10 to
train/val/test.

Catalogues name the families a listing covers: ``v1`` the 16 families the shipped grasp set was made from (defined
here; what :func:`list_objects` lists unless asked, so existing commands list what they did), ``v2`` those plus the
ten of :mod:`service.procedural.families` (superellipsoids, turned, swept, handles, slabs, handled boxes, tools,
figurines, convex unions, open shells). A family keeps its instances' ids, seeds and splits in every catalogue, so
adding families never moves an existing instance; :mod:`service.procedural.catalogue` draws weighted mixes across
them and resolves any family's ids. The families, their sizes and their figures: ``docs/decisions/object-families.md``.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import manifold3d as mf
import numpy as np
import trimesh

from service.procedural.blocks import (
    arc,
    box,
    cylinder,
    random_rotation_degrees,
    revolve,
    sphere,
    torus,
    uniform,
)
from service.procedural.families import NEW_FAMILIES, SURFACE_FAMILIES

MIN_EXTENT_M = 0.03
MAX_EXTENT_M = 0.30
MIN_VERTICES = 2500
TARGET_VERTICES = 6000
MAX_VERTICES = 60_000
DEGENERATE_M2 = 1e-18  # a face with less area has no reliable normal (booleans leave slivers above this)
ATTEMPTS = 4
SPLITS = ("train", "val", "test")
DEFAULT_TEST_FAMILIES = ("mug", "wine_glass", "pan")
DEFAULT_FRACTIONS = (0.8, 0.1, 0.1)

Shape = mf.Manifold | trimesh.Trimesh
FamilyFn = Callable[[np.random.Generator], tuple[Shape, dict[str, Any]]]


class ObjectGenerationError(RuntimeError):
    """A family produced a mesh that is not a valid graspable object (should never happen; reported loudly)."""


@dataclass(frozen=True)
class ObjectSpec:
    """One instance: id ``<family>-<index:04d>``, its seed and its split; ``solid`` False for a single-sided open
    surface (no inside, no volume: a consumer must not take signed distances or inside tests on it)."""

    object_id: str
    family: str
    index: int
    seed: int
    split: str
    held_out_family: bool
    solid: bool = True


@dataclass
class ProceduralObject:
    """A generated instance: the bbox-centred mesh (watertight when ``spec.solid``), the sampled parameters and a
    content hash."""

    spec: ObjectSpec
    mesh: trimesh.Trimesh
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def extent(self) -> float:
        """Largest bounding-box side in metres."""
        return float(self.mesh.extents.max())

    def content_hash(self) -> str:
        """sha256 of the vertices (rounded to 1 µm) and faces, to check determinism across runs and machines."""
        v = np.round(np.asarray(self.mesh.vertices) * 1e6).astype(np.int64)
        return hashlib.sha256(v.tobytes() + np.asarray(self.mesh.faces, dtype=np.int64).tobytes()).hexdigest()


# ------------------------------------------------------------------------------------------------------------------
# Families
# ------------------------------------------------------------------------------------------------------------------

def _box_family(rng):
    x, y, z = uniform(rng, 0.03, 0.22), uniform(rng, 0.03, 0.15), uniform(rng, 0.02, 0.2)
    return box(x, y, z), {"x": x, "y": y, "z": z}


def _cylinder_family(rng):
    r, h = uniform(rng, 0.015, 0.06), uniform(rng, 0.03, 0.25)
    return cylinder(h, r), {"radius": r, "height": h}


def _sphere_family(rng):
    r = uniform(rng, 0.015, 0.07)
    return sphere(r), {"radius": r}


def _capsule_family(rng):
    r, length = uniform(rng, 0.01, 0.04), uniform(rng, 0.03, 0.2)
    a = sphere(r).translate([0, 0, -length / 2])
    b = sphere(r).translate([0, 0, length / 2])
    return mf.Manifold.batch_hull([a, b]), {"radius": r, "length": length}


def _cone_family(rng):
    r = uniform(rng, 0.02, 0.07)
    r_top = r * uniform(rng, 0.0, 0.5)
    h = uniform(rng, 0.04, 0.2)
    return cylinder(h, r, r_top), {"radius_low": r, "radius_high": r_top, "height": h}


def _torus_family(rng):
    major = uniform(rng, 0.025, 0.1)
    minor = uniform(rng, 0.007, min(0.03, 0.5 * major))
    return torus(major, minor), {"major_radius": major, "minor_radius": minor}


def _mug_family(rng):
    r, h = uniform(rng, 0.03, 0.05), uniform(rng, 0.07, 0.12)
    wall, bottom = uniform(rng, 0.003, 0.006), uniform(rng, 0.005, 0.01)
    body = cylinder(h, r) - cylinder(h, r - wall).translate([0, 0, bottom])
    grip_h = uniform(rng, 0.5, 0.8) * h
    handle_minor = uniform(rng, 0.005, 0.008)
    # a half torus in the xz plane, its ends buried in the wall
    handle = torus(grip_h / 2, handle_minor, 180.0).rotate([90.0, 0.0, 0.0]).rotate([0.0, 90.0, 0.0])
    handle = handle.translate([r - wall / 2, 0.0, uniform(rng, -0.05, 0.05) * h])
    return body + handle, {"radius": r, "height": h, "wall": wall, "handle_span": grip_h,
                           "handle_radius": handle_minor}


def _bottle_family(rng):
    rb, hb = uniform(rng, 0.025, 0.045), uniform(rng, 0.08, 0.17)
    rn, hn = uniform(rng, 0.009, 0.016), uniform(rng, 0.025, 0.06)
    shoulder = uniform(rng, 0.02, 0.05)
    rc = rn + 0.002
    z0 = -(hb + shoulder + hn) / 2
    fillet = min(0.005, rb / 4)
    profile = [(0.0, z0), (rb - fillet, z0), *arc(rb - fillet, z0 + fillet, fillet, fillet, -np.pi / 2, 0, 6)[1:],
               (rb, z0 + hb)]
    t = np.linspace(0, 1, 12)[1:]
    profile += [(rn + (rb - rn) * (1 + np.cos(np.pi * s)) / 2, z0 + hb + shoulder * s) for s in t]
    profile += [(rn, z0 + hb + shoulder + hn - 0.012), (rc, z0 + hb + shoulder + hn - 0.012),
                (rc, z0 + hb + shoulder + hn), (0.0, z0 + hb + shoulder + hn)]
    return revolve(profile), {"body_radius": rb, "body_height": hb, "neck_radius": rn, "neck_height": hn,
                               "shoulder": shoulder}


def _wine_glass_family(rng):
    rf, tf = uniform(rng, 0.03, 0.045), uniform(rng, 0.003, 0.005)
    rs, hs = uniform(rng, 0.003, 0.005), uniform(rng, 0.05, 0.09)
    rb, hb = uniform(rng, 0.035, 0.05), uniform(rng, 0.07, 0.11)
    wall = uniform(rng, 0.002, 0.003)
    z_bowl = tf + hs
    outer = [(rb * np.sin(np.pi / 2 * s) ** 0.7, z_bowl + hb * (1 - np.cos(np.pi / 2 * s)) ** 0.9)
             for s in np.linspace(0.15, 1, 14)]
    outer = [(max(r, rs + 0.002), z) for r, z in outer]
    top = z_bowl + hb
    inner = [(max(r - wall, 0.0), max(z + wall, z_bowl + 2 * wall)) for r, z in outer[::-1]]
    inner = [p for p in inner if p[0] > 0.0 and p[1] < top]
    profile = [(0.0, 0.0), (rf, 0.0), (rf, tf), (rs, tf + 0.004), (rs, z_bowl), *outer, (rb - wall, top), *inner,
               (0.0, z_bowl + 2 * wall)]
    return revolve(profile), {"foot_radius": rf, "stem_radius": rs, "stem_height": hs, "bowl_radius": rb,
                               "bowl_height": hb, "wall": wall}


def _bowl_family(rng):
    r, h = uniform(rng, 0.05, 0.12), 0.0
    h = r * uniform(rng, 0.4, 0.8)
    wall, base = uniform(rng, 0.003, 0.006), r * uniform(rng, 0.3, 0.5)
    s = np.linspace(0, 1, 16)
    outer = [(base + (r - base) * np.sin(np.pi / 2 * t), h * (1 - np.cos(np.pi / 2 * t))) for t in s]
    inner = [(max(x - wall, 0.0), min(max(z + wall, wall), h)) for x, z in outer[::-1]]
    profile = [(0.0, 0.0), *outer, *inner[1:], (0.0, wall)]
    return revolve(profile), {"radius": r, "height": h, "wall": wall, "base_radius": base}


def _plate_family(rng):
    r = uniform(rng, 0.08, 0.14)
    rc, h, t = r * uniform(rng, 0.55, 0.75), uniform(rng, 0.012, 0.025), uniform(rng, 0.003, 0.005)
    profile = [(0.0, 0.0), (rc, 0.0), (r, h - t), (r, h), (r - t, h), (rc - t * 0.5, t), (0.0, t)]
    return revolve(profile, 64), {"radius": r, "centre_radius": rc, "height": h, "thickness": t}


def _hammer_family(rng):
    rh, length = uniform(rng, 0.01, 0.017), uniform(rng, 0.18, 0.27)
    hl, hw = uniform(rng, 0.07, 0.12), uniform(rng, 0.02, 0.035)
    handle = cylinder(length, rh)
    head = box(hl, hw, hw).translate([hl * uniform(rng, -0.2, 0.2), 0.0, length / 2 - hw / 2])
    return handle + head, {"handle_radius": rh, "handle_length": length, "head_length": hl, "head_width": hw}


def _pan_family(rng):
    r, h, wall = uniform(rng, 0.06, 0.1), uniform(rng, 0.02, 0.045), uniform(rng, 0.003, 0.005)
    pan = cylinder(h, r, r * 1.08) - cylinder(h, r - wall, r * 1.08 - wall).translate([0, 0, wall])
    hl = uniform(rng, 0.06, max(0.07, 0.28 - 2 * r * 1.08))
    hw, ht = uniform(rng, 0.018, 0.028), uniform(rng, 0.006, 0.012)
    handle = box(hl + wall * 2, hw, ht).translate([r * 1.04 + hl / 2, 0.0, h / 2 - ht])
    return pan + handle, {"radius": r, "height": h, "wall": wall, "handle_length": hl, "handle_width": hw}


def _convex_hull_family(rng):
    axes = rng.uniform(0.015, 0.08, 3)
    n = int(rng.integers(8, 30))
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = d * axes * rng.uniform(0.6, 1.0, (n, 1))
    return mf.Manifold.hull_points(pts), {"n_points": n, "ax": axes[0], "ay": axes[1], "az": axes[2]}


def _superquadric_family(rng):
    a, b, c = (float(x) for x in rng.uniform(0.015, 0.08, 3))
    e1, e2 = uniform(rng, 0.3, 1.6), uniform(rng, 0.3, 1.6)
    sphere = trimesh.creation.icosphere(subdivisions=5)
    u = np.asarray(sphere.vertices)

    def f(p: np.ndarray) -> np.ndarray:
        x, y, z = np.abs(p[:, 0]) / a, np.abs(p[:, 1]) / b, np.abs(p[:, 2]) / c
        return (x ** (2 / e2) + y ** (2 / e2)) ** (e2 / e1) + z ** (2 / e1)

    s = f(u) ** (-e1 / 2)  # F(s·u) = s^(2/e1)·F(u) = 1
    mesh = trimesh.Trimesh(u * s[:, None], sphere.faces, process=True)
    return mesh, {"a": a, "b": b, "c": c, "e1": e1, "e2": e2}


def _toy_family(rng):
    parts = int(rng.integers(3, 7))
    scale = uniform(rng, 0.02, 0.05)
    shape = None
    kinds = []
    for _ in range(parts):
        kind = ["box", "sphere", "cylinder", "capsule"][int(rng.integers(0, 4))]
        kinds.append(kind)
        s = scale * rng.uniform(0.5, 1.2, 3)
        if kind == "box":
            p = box(*s)
        elif kind == "sphere":
            p = sphere(float(s[0]) / 2)
        elif kind == "cylinder":
            p = cylinder(float(s[2]), float(s[0]) / 2)
        else:
            p = mf.Manifold.batch_hull([sphere(float(s[0]) / 3).translate([0, 0, -float(s[2]) / 2]),
                                        sphere(float(s[0]) / 3).translate([0, 0, float(s[2]) / 2])])
        p = p.rotate(random_rotation_degrees(rng))
        if shape is None:
            shape = p
            continue
        lo, hi = np.asarray(shape.bounding_box()[:3]), np.asarray(shape.bounding_box()[3:])
        centre = (lo + hi) / 2 + (hi - lo) / 2 * rng.uniform(-0.8, 0.8, 3)  # inside the current bbox → overlap
        moved = p.translate([float(x) for x in centre])
        merged = shape + moved
        if len(merged.decompose()) == 1:
            shape = merged
    return shape, {"parts": parts, "scale": scale, "kinds": ",".join(kinds)}


FAMILIES: dict[str, FamilyFn] = {
    "box": _box_family,
    "cylinder": _cylinder_family,
    "sphere": _sphere_family,
    "capsule": _capsule_family,
    "cone": _cone_family,
    "torus": _torus_family,
    "mug": _mug_family,
    "bottle": _bottle_family,
    "wine_glass": _wine_glass_family,
    "bowl": _bowl_family,
    "plate": _plate_family,
    "hammer": _hammer_family,
    "pan": _pan_family,
    "convex_hull": _convex_hull_family,
    "superquadric": _superquadric_family,
    "toy": _toy_family,
}
CATALOGUES: dict[str, tuple[str, ...]] = {"v1": tuple(FAMILIES)}
FAMILIES.update(NEW_FAMILIES)
CATALOGUES["v2"] = tuple(FAMILIES)
LATEST_CATALOGUE = "v2"
LISTING_CATALOGUE = "v1"  # what list_objects lists by default: the listing the shipped sets and their commands use


# ------------------------------------------------------------------------------------------------------------------
# Generation, checks and splits
# ------------------------------------------------------------------------------------------------------------------

def _to_trimesh(shape: Shape, merge: bool = True) -> trimesh.Trimesh:
    if isinstance(shape, trimesh.Trimesh):
        return shape
    if shape.is_empty():
        raise ObjectGenerationError("family produced an empty solid")
    # near-uniform edges (~TARGET_VERTICES vertices): BPS samples vertices, so caps and sides must be populated
    edge = float(np.sqrt(4.0 * shape.surface_area() / (np.sqrt(3.0) * TARGET_VERTICES)))
    shape = shape.refine_to_length(edge)
    while shape.num_vert() < MIN_VERTICES:
        shape = shape.refine(2)
    m = shape.to_mesh64()
    # merge=False keeps manifold3d's own vertex sharing: merging by distance can pinch a boolean's near-coincident
    # (but distinct) vertices into a non-manifold mesh
    return trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts), process=merge)


def _refine_trimesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    while len(mesh.vertices) < MIN_VERTICES:
        mesh = mesh.subdivide()  # flat midpoint split: the shape is unchanged
    return mesh


def check_object(mesh: trimesh.Trimesh, solid: bool = True, strict: bool = False) -> list[str]:
    """Problems that disqualify a mesh as a procedural object (empty list = fine): a solid must be watertight with
    positive volume; a surface (``solid`` False) must have at most two faces an edge and a boundary; either must be
    one consistently wound piece 3–30 cm across, and (surfaces, or ``strict``) have no degenerate faces."""
    problems = []
    if (strict or not solid) and np.any(mesh.area_faces <= DEGENERATE_M2):
        problems.append("degenerate faces")
    if solid:
        if not mesh.is_watertight:
            problems.append("not watertight")
        if not mesh.volume > 0:
            problems.append(f"non-positive volume {mesh.volume}")
    else:
        _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
        if counts.max() > 2:
            problems.append("an edge with more than two faces")
        if not np.any(counts == 1):
            problems.append("a surface without a boundary")
    if not mesh.is_winding_consistent:
        problems.append("inconsistent winding")
    ext = float(mesh.extents.max())
    if not (MIN_EXTENT_M - 1e-9 <= ext <= MAX_EXTENT_M + 1e-9):
        problems.append(f"extent {ext:.4f} m outside [{MIN_EXTENT_M}, {MAX_EXTENT_M}]")
    if len(trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(mesh.faces)))) != 1:
        problems.append("more than one connected component")
    return problems


def _finish(shape: Shape, merge: bool) -> tuple[trimesh.Trimesh, float]:
    """Refine, scale into [MIN_EXTENT_M, MAX_EXTENT_M] (returns the scale) and centre a family's shape."""
    mesh = _refine_trimesh(_to_trimesh(shape, merge))
    ext = float(mesh.extents.max())
    scale = 1.0
    if ext > MAX_EXTENT_M:
        scale = MAX_EXTENT_M / ext * 0.999
    elif ext < MIN_EXTENT_M:
        scale = MIN_EXTENT_M / ext * 1.001
    if scale != 1.0:
        mesh.apply_scale(scale)
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    return mesh, scale


def make_object(family: str, seed: int, spec: ObjectSpec | None = None) -> ProceduralObject:
    """Generate one instance of ``family`` from ``seed``: bbox-centred, metres, scaled into 3–30 cm, checked. A
    ``v2`` family whose draw fails the checks draws again from the same generator (deterministic; at most
    :data:`ATTEMPTS` draws, ``params['attempt']`` says which one was kept); a ``v1`` family gets one draw."""
    if family not in FAMILIES:
        raise KeyError(f"unknown object family {family!r}; known: {sorted(FAMILIES)}")
    legacy = family in CATALOGUES["v1"]
    solid = family not in SURFACE_FAMILIES
    rng = np.random.Generator(np.random.PCG64(seed))
    attempt = 0
    while True:
        shape, params = FAMILIES[family](rng)
        mesh, scale = _finish(shape, merge=legacy)
        if len(mesh.vertices) > MAX_VERTICES:
            problems = [f"{len(mesh.vertices)} vertices"]
        else:
            problems = check_object(mesh, solid, strict=not legacy)
        if not problems or attempt + 1 >= (1 if legacy else ATTEMPTS):
            break
        attempt += 1
    if problems:
        raise ObjectGenerationError(f"{family} seed {seed}: " + "; ".join(problems))
    params = {**params, "scale": scale} if legacy else {**params, "scale": scale, "attempt": attempt}
    if spec is None:
        spec = ObjectSpec(object_id=f"{family}-seed{seed}", family=family, index=-1, seed=seed, split="",
                          held_out_family=False, solid=solid)
    return ProceduralObject(spec=spec, mesh=mesh, params=params)


def _instance_seed(base_seed: int, family: str, index: int, salt: int = 0) -> int:
    ss = np.random.SeedSequence([base_seed, zlib.crc32(family.encode()), index, salt])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def instance_spec(family: str, index: int, seed: int = 0, test_families: Sequence[str] = DEFAULT_TEST_FAMILIES,
                  fractions: tuple[float, float, float] = DEFAULT_FRACTIONS) -> ObjectSpec:
    """The spec of one instance, from (base seed, family, index) alone: what every listing holds for it."""
    held = family in test_families
    if held:
        split = "test"
    else:
        u = _instance_seed(seed, family, index, salt=1) / 2**32
        split = "train" if u < fractions[0] else ("val" if u < fractions[0] + fractions[1] else "test")
    return ObjectSpec(object_id=f"{family}-{index:04d}", family=family, index=index,
                      seed=_instance_seed(seed, family, index), split=split, held_out_family=held,
                      solid=family not in SURFACE_FAMILIES)


def check_families(families: Sequence[str], test_families: Sequence[str] = (),
                   fractions: tuple[float, float, float] = DEFAULT_FRACTIONS) -> None:
    """Raise KeyError for unknown families and ValueError for split fractions that do not sum to 1."""
    unknown = sorted(set(families) - set(FAMILIES)) + sorted(set(test_families) - set(FAMILIES))
    if unknown:
        raise KeyError(f"unknown object families: {unknown}")
    if abs(sum(fractions) - 1.0) > 1e-9:
        raise ValueError("split fractions must sum to 1")


def list_objects(n_per_family: int = 50, *, seed: int = 0, families: Sequence[str] | None = None,
                 test_families: Sequence[str] = DEFAULT_TEST_FAMILIES,
                 fractions: tuple[float, float, float] = DEFAULT_FRACTIONS,
                 catalogue: str = LISTING_CATALOGUE) -> list[ObjectSpec]:
    """Deterministic list of instances (no meshes built), family by family: ``families``, else the catalogue's
    (``v1`` unless asked: ``catalogue="v2"`` adds the new families after v1's, whose listing it begins with);
    seeds and splits depend only on (seed, family, index)."""
    if catalogue not in CATALOGUES:
        raise KeyError(f"unknown catalogue {catalogue!r}; known: {sorted(CATALOGUES)}")
    fams = list(CATALOGUES[catalogue]) if families is None else list(families)
    check_families(fams, test_families, fractions)
    return [instance_spec(fam, i, seed, test_families, fractions) for fam in fams for i in range(n_per_family)]


def split_objects(specs: Sequence[ObjectSpec]) -> dict[str, list[ObjectSpec]]:
    """Group specs by split: {'train': [...], 'val': [...], 'test': [...]}."""
    out: dict[str, list[ObjectSpec]] = {s: [] for s in SPLITS}
    for spec in specs:
        out[spec.split].append(spec)
    return out


def generate(spec: ObjectSpec) -> ProceduralObject:
    """Build the mesh of a listed instance."""
    return make_object(spec.family, spec.seed, spec)


def generate_split(split: str, n_per_family: int = 50, **kwargs: Any) -> list[ProceduralObject]:
    """Build every instance of one split (``train``/``val``/``test``) of :func:`list_objects`."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}")
    return [generate(s) for s in list_objects(n_per_family, **kwargs) if s.split == split]


def write_objects(objects: Sequence[ProceduralObject], out_dir: str | Path) -> Path:
    """Write each object as ``<out_dir>/<split>/<object_id>.ply`` plus ``manifest.json`` (spec, params, extent,
    vertex/face counts, content hash); returns the manifest path."""
    out = Path(out_dir)
    entries = []
    for obj in objects:
        rel = Path(obj.spec.split or "unsplit") / f"{obj.spec.object_id}.ply"
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        obj.mesh.export(out / rel)
        entries.append({**asdict(obj.spec), "path": str(rel), "params": obj.params, "extent_m": obj.extent,
                        "n_vertices": len(obj.mesh.vertices), "n_faces": len(obj.mesh.faces),
                        "content_sha256": obj.content_hash()})
    manifest = out / "manifest.json"
    manifest.write_text(json.dumps({"objects": entries}, indent=1) + "\n")
    return manifest
