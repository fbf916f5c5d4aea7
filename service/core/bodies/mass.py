"""The mass of a skinned body and its centre as a function of the pose.

Each vertex carries the body volume nearest to it in the rest pose (the closed rest mesh's interior sampled on a
grid). Under linear-blend skinning the centre of mass of those vertex masses is Σ_j m_j·p_j + G_j·D_j over the
joints j (m_j: the mass the joint skins, D_j: its moment about the joint at rest, p_j and G_j: the posed joint and
its global rotation), which is cheap to evaluate and to differentiate by the joint rotations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

MASS_GRID_M = 0.015  # the rest body's interior sampled at this pitch


def vertex_masses(rest_vertices: np.ndarray, faces: np.ndarray, subset: np.ndarray | None = None,
                  pitch: float = MASS_GRID_M) -> np.ndarray:
    """Masses [S] (summing to 1) of the vertices ``subset`` (default: all) such that Σ m·v is the rest body's centre
    of mass at uniform density: the body's interior on a grid, each point counted to its nearest subset vertex."""
    mesh = trimesh.Trimesh(np.asarray(rest_vertices, dtype=np.float64), np.asarray(faces), process=False)
    ids = np.arange(len(mesh.vertices)) if subset is None else np.asarray(subset)
    lo, hi = mesh.bounds
    axes = [np.arange(a + pitch / 2, b, pitch) for a, b in zip(lo, hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = grid[mesh.contains(grid)]
    _, nearest = cKDTree(mesh.vertices[ids]).query(inside)
    counts = np.bincount(nearest, minlength=len(ids)).astype(np.float64)
    return counts / counts.sum()


@dataclass
class JointMasses:
    """Per-joint masses [B, J] (summing to 1) and rest moments [B, J, 3] of a batch of shaped bodies."""

    mass: torch.Tensor
    moment: torch.Tensor  # Σ_v m_v·W_vj·(v_rest − p_rest_j)

    @classmethod
    def of(cls, masses: torch.Tensor, lbs_weights: torch.Tensor, rest_vertices: torch.Tensor,
           rest_joints: torch.Tensor) -> JointMasses:
        """From vertex masses [V], skinning weights [V, J], rest vertices [B, V, 3] and rest joints [B, J, 3]."""
        mw = masses[:, None] * lbs_weights  # [V, J]
        mass = mw.sum(0).expand(len(rest_joints), -1)
        moment = torch.einsum("vj,bvc->bjc", mw, rest_vertices) - mass[..., None] * rest_joints
        return cls(mass, moment)

    def moments(self, rot_all: torch.Tensor, pos_all: torch.Tensor) -> torch.Tensor:
        """Each joint's mass moment about the origin in the posed body [B, J, 3]: m_j·p_j + G_j·D_j."""
        return self.mass[..., None] * pos_all + (rot_all @ self.moment[..., None])[..., 0]

    def centre(self, rot_all: torch.Tensor, pos_all: torch.Tensor) -> torch.Tensor:
        """Centre of mass [B, 3] of the bodies posed with global rotations [B, J, 3, 3] and joints [B, J, 3]."""
        return self.moments(rot_all, pos_all).sum(1) / self.mass.sum(1, keepdim=True)
