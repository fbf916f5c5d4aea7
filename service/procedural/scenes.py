"""Procedural scenes in the world frame (z-up, metres, floor z = 0): receptacles and objects built from boxes and
cylinders, for the bundled examples, tests, benchmarks and evaluation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh


@dataclass
class Scene:
    """An object resting on a receptacle (both world-frame meshes)."""

    name: str
    object: trimesh.Trimesh
    receptacle: trimesh.Trimesh


def box(extents: tuple[float, float, float], centre: tuple[float, float, float]) -> trimesh.Trimesh:
    """Axis-aligned box with the given full extents, centred at ``centre``."""
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(centre)
    return m


def union_of_boxes(boxes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Concatenate parts without merging them (furniture meshes are usually many separate, open parts)."""
    return trimesh.util.concatenate(boxes)


def shelf_unit(width: float = 0.8, depth: float = 0.4, height: float = 1.8, thickness: float = 0.02,
               shelf_tops: tuple[float, ...] = (0.45, 0.90, 1.35), plinth: float = 0.08) -> trimesh.Trimesh:
    """An open-front cabinet centred at x = y = 0, front face towards −y: sides, back, top, plinth, shelves."""
    w, d, h, t = width, depth, height, thickness
    parts = [
        box((t, d, h), (-w / 2 + t / 2, 0, h / 2)),
        box((t, d, h), (w / 2 - t / 2, 0, h / 2)),
        box((w, t, h), (0, d / 2 - t / 2, h / 2)),
        box((w, d, t), (0, 0, h - t / 2)),
        box((w, d, plinth), (0, 0, plinth / 2)),
    ]
    parts += [box((w - 2 * t, d - t, t), (0, -t / 2, z - t / 2)) for z in shelf_tops]
    return union_of_boxes(parts)


def table(width: float = 1.2, depth: float = 0.7, height: float = 0.75, top: float = 0.03,
          leg: float = 0.05) -> trimesh.Trimesh:
    """A four-legged table centred at x = y = 0, top surface at ``height``."""
    parts = [box((width, depth, top), (0, 0, height - top / 2))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(box((leg, leg, height - top),
                             (sx * (width / 2 - leg / 2), sy * (depth / 2 - leg / 2), (height - top) / 2)))
    return union_of_boxes(parts)


def drawer_cabinet(width: float = 0.6, depth: float = 0.5, height: float = 0.8, drawer_top: float = 0.55,
                   drawer_height: float = 0.15, pull_out: float = 0.35, wall: float = 0.015,
                   front_slit: tuple[float, float] | None = None) -> trimesh.Trimesh:
    """A cabinet (front towards −y) with one open drawer pulled out by ``pull_out``; the drawer is an open box.

    ``front_slit`` = (x0, x1) cuts a vertical gap through the drawer's front wall between those x positions.
    """
    w, d = width, depth
    bottom = drawer_top - drawer_height
    carcass = [
        box((w, d, bottom), (0, 0, bottom / 2)),
        box((w, d, height - drawer_top), (0, 0, (height + drawer_top) / 2)),
        box((wall, d, drawer_height), (-w / 2 + wall / 2, 0, bottom + drawer_height / 2)),
        box((wall, d, drawer_height), (w / 2 - wall / 2, 0, bottom + drawer_height / 2)),
        box((w, wall, drawer_height), (0, d / 2 - wall / 2, bottom + drawer_height / 2)),
    ]
    iw, idp, ih, y0 = w - 4 * wall, d - 2 * wall, drawer_height - 0.03, -pull_out
    z0 = bottom + 0.005
    drawer = [
        box((iw, idp, wall), (0, y0, z0 + wall / 2)),
        box((wall, idp, ih), (-iw / 2 + wall / 2, y0, z0 + ih / 2)),
        box((wall, idp, ih), (iw / 2 - wall / 2, y0, z0 + ih / 2)),
        box((iw, wall, ih), (0, y0 + idp / 2 - wall / 2, z0 + ih / 2)),
    ]
    front_y = y0 - idp / 2 + wall / 2
    if front_slit is None:
        drawer.append(box((iw, wall, ih), (0, front_y, z0 + ih / 2)))
    else:
        x0, x1 = front_slit
        for lo, hi in ((-iw / 2, x0), (x1, iw / 2)):
            drawer.append(box((hi - lo, wall, ih), ((lo + hi) / 2, front_y, z0 + ih / 2)))
    return union_of_boxes(carcass + drawer)


def cup(radius: float = 0.04, height: float = 0.10, sections: int = 24) -> trimesh.Trimesh:
    """A closed cylinder standing on z = 0, centred on the z axis."""
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_translation((0, 0, height / 2))
    return m


def place(mesh: trimesh.Trimesh, x: float, y: float, z: float) -> trimesh.Trimesh:
    """A copy of ``mesh`` translated so that its base (lowest point) centre is at (x, y, z)."""
    m = mesh.copy()
    lo, hi = m.bounds
    m.apply_translation((x - (lo[0] + hi[0]) / 2, y - (lo[1] + hi[1]) / 2, z - lo[2]))
    return m


def open_bin(extents: tuple[float, float, float], centre: tuple[float, float, float]) -> trimesh.Trimesh:
    """An axis-aligned box without its top (an open sheet of five sides), centred at ``centre``."""
    m = trimesh.creation.box(extents=extents)
    m.update_faces(m.face_normals[:, 2] < 0.5)
    m.remove_unreferenced_vertices()
    m.apply_translation(centre)
    return m


def storage_pod(levels: int = 9, columns: int = 5, rows: int = 4, width: float = 1.0, depth: float = 1.0,
                height: float = 2.3, thickness: float = 0.02, free: tuple[int, int] = (3, 2)) -> Scene:
    """A storage unit of many separate parts (front towards −y): four posts, a back panel, ``levels`` + 1 shelves,
    dividers between ``columns`` cubbies and ``rows`` open bins in each cubby (not watertight: the bins are open
    sheets). The front bin of cubby ``free`` = (level, column) is left out and a cup stands there."""
    w, d, h, t = width, depth, height, thickness
    parts = [box((0.04, 0.04, h), (sx * (w / 2 - 0.02), sy * (d / 2 - 0.02), h / 2)) for sx in (-1, 1)
             for sy in (-1, 1)]
    parts.append(box((w, t, h), (0, d / 2 - t / 2, h / 2)))
    shelves = np.linspace(0.1, h - 0.05, levels + 1)
    parts += [box((w, d, t), (0, 0, z)) for z in shelves]
    cw, cd = w / columns, d / rows
    for level in range(levels):
        z0, z1 = shelves[level] + t / 2, shelves[level + 1] - t / 2
        parts += [box((t, d - 0.1, z1 - z0), (-w / 2 + c * cw, -0.05, (z0 + z1) / 2)) for c in range(1, columns)]
        bin_h = 0.6 * (z1 - z0)
        for c in range(columns):
            for r in range(rows):
                if (level, c) != free or r:
                    parts.append(open_bin((cw - 0.05, cd - 0.08, bin_h),
                                          (-w / 2 + (c + 0.5) * cw, -d / 2 + (r + 0.5) * cd, z0 + bin_h / 2 + 0.002)))
    level, column = free
    cup_at = (-w / 2 + (column + 0.5) * cw, -d / 2 + 0.5 * cd, float(shelves[level]) + t / 2)
    return Scene(name="cup_in_storage_pod", object=place(cup(), *cup_at), receptacle=union_of_boxes(parts))


def subdivide_to(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    """Subdivide a mesh (same geometry) until it has about ``faces`` faces; used to make large test meshes."""
    m = mesh
    while len(m.faces) * 4 <= faces:
        m = m.subdivide()
    if len(m.faces) < faces:
        extra = faces - len(m.faces)
        # Split a prefix of faces once more: T-junctions, same geometry, exactly the requested count.
        idx = np.arange(min(len(m.faces), (extra + 2) // 3))
        m = m.subdivide(face_index=idx)
    return m


def shelf_scene(on: str = "mid") -> Scene:
    """The benchmark scene of the research notes: a cup on the 0.90 m shelf (``mid``) or on the top (``top``)."""
    shelf = shelf_unit()
    z = {"mid": 0.90, "top": 1.80, "low": 0.45}[on]
    return Scene(name=f"cup_{on}", object=place(cup(), 0.0, -0.05, z), receptacle=shelf)


def sample_scene(seed: int = 3) -> Scene:
    """The bundled demo scene: a mug (the held-out mug family, instance ``seed``) near the front of the 0.90 m
    shelf of a shelf unit standing at the origin, open side towards −y."""
    from service.procedural.objects import make_object  # procedural objects (manifold3d booleans)

    mug = make_object("mug", seed).mesh
    return Scene(name="mug_on_shelf", object=place(mug, 0.05, -0.09, 0.90), receptacle=shelf_unit())


def wall_cabinet(width: float = 0.8, depth: float = 0.35, bottom: float = 1.45, height: float = 0.6,
                 thickness: float = 0.02, shelf: float | None = None) -> trimesh.Trimesh:
    """An open-front cabinet hung on a wall (front towards −y): the wall panel behind it, floor to 2.4 m, and the
    cabinet's sides, top, bottom and an optional middle shelf."""
    w, d, t = width, depth, thickness
    top = bottom + height
    parts = [
        box((2.0, 0.1, 2.4), (0, d / 2 + 0.05, 1.2)),  # the wall
        box((t, d, height), (-w / 2 + t / 2, 0, bottom + height / 2)),
        box((t, d, height), (w / 2 - t / 2, 0, bottom + height / 2)),
        box((w, d, t), (0, 0, bottom + t / 2)),
        box((w, d, t), (0, 0, top - t / 2)),
    ]
    if shelf is not None:
        parts.append(box((w - 2 * t, d - t, t), (0, -t / 2, shelf - t / 2)))
    return union_of_boxes(parts)


def sofa(width: float = 1.8, depth: float = 0.85, seat: float = 0.42, back: float = 0.85, arm: float = 0.62,
         arm_width: float = 0.2) -> trimesh.Trimesh:
    """A sofa (front towards −y): seat block, backrest along the back, an arm at each end."""
    inner = width - 2 * arm_width
    parts = [
        box((inner, depth - 0.2, seat), (0, -0.1, seat / 2)),
        box((inner, 0.2, back), (0, depth / 2 - 0.1, back / 2)),
        box((arm_width, depth, arm), (-width / 2 + arm_width / 2, 0, arm / 2)),
        box((arm_width, depth, arm), (width / 2 - arm_width / 2, 0, arm / 2)),
    ]
    return union_of_boxes(parts)


def counter_with_overhang(width: float = 1.6, depth: float = 0.6, height: float = 0.9, top: float = 0.04,
                          overhang: float = 0.05, upper_bottom: float = 1.45, upper_depth: float = 0.35
                          ) -> trimesh.Trimesh:
    """A kitchen counter (front towards −y) whose worktop overhangs the base, with a closed wall cabinet above
    overhanging the worktop's back half, and the wall behind."""
    parts = [
        box((width, depth - overhang, height - top), (0, overhang / 2, (height - top) / 2)),
        box((width, depth, top), (0, 0, height - top / 2)),
        box((width, upper_depth, 0.7), (0, depth / 2 - upper_depth / 2, upper_bottom + 0.35)),
        box((2.4, 0.1, 2.4), (0, depth / 2 + 0.05, 1.2)),
    ]
    return union_of_boxes(parts)


def stool(height: float = 0.25, size: float = 0.35, top: float = 0.03, leg: float = 0.035) -> trimesh.Trimesh:
    """A low four-legged stool centred at x = y = 0, seat surface at ``height``."""
    parts = [box((size, size, top), (0, 0, height - top / 2))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(box((leg, leg, height - top), (sx * (size / 2 - leg / 2), sy * (size / 2 - leg / 2),
                                                        (height - top) / 2)))
    return union_of_boxes(parts)
