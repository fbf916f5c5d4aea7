"""Small meshes the tests build their cases from."""

import trimesh


def two_boxes(dx: float) -> trimesh.Trimesh:
    """Two 4 cm cubes as one mesh, the second ``dx`` along x from the first (overlapping when dx < 0.04)."""
    a = trimesh.creation.box((0.04, 0.04, 0.04))
    b = trimesh.creation.box((0.04, 0.04, 0.04))
    b.apply_translation([dx, 0.0, 0.0])
    return trimesh.util.concatenate([a, b])
