"""Geometry: mesh ingestion and repair, ray casting, volumetric collision, cached obstacle scenes."""

from service.core.geometry.mesh import MeshLimits, RepairReport
from service.core.geometry.raycast import RayCaster
from service.core.geometry.scene import ObstacleScene

__all__ = ["MeshLimits", "ObstacleScene", "RayCaster", "RepairReport"]
