"""The ModelBundle: everything a process loads once (assets, networks, caches) and passes down explicitly."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from service.core.bodies import registry as body_registry
from service.core.bodies.registry import BodyModels
from service.core.device import resolve_device
from service.core.geometry.raycast import RayCaster
from service.core.geometry.scene import SceneCache


def ray_engine_works() -> bool:
    """True when Embree answers a one-triangle query correctly."""
    tri = trimesh.Trimesh([[0, 0, 1], [1, 0, 1], [0, 1, 1]], [[0, 1, 2]], process=False)
    try:
        return bool(RayCaster(tri).any_hit(np.array([0.2, 0.2, 0.0]), np.array([[0.0, 0.0, 1.0]]))[0])
    except Exception:
        return False


@dataclass
class AssetInfo:
    """One loaded asset as ``GET /v1/models`` describes it."""

    id: str
    kind: str
    provenance: str  # "standin" (shipped, free) or "official" (user-supplied, licensed)
    path: str
    sha256: dict[str, str] = field(default_factory=dict)
    licence: str = ""

    def as_dict(self) -> dict:
        return {"id": self.id, "kind": self.kind, "provenance": self.provenance, "path": self.path,
                "sha256": self.sha256, "licence": self.licence}


@dataclass
class ModelBundle:
    """Loaded once per process (API server or worker)."""

    device: str = "cpu"
    model_dir: Path | None = None
    scene_cache: SceneCache = field(default_factory=SceneCache)
    assets: list[AssetInfo] = field(default_factory=list)
    loaded: bool = False
    bodies: BodyModels | None = None  # SMPL-X / MANO models by asset id, built on first use

    @classmethod
    def load(cls, *, device: str = "auto", model_dir: Path | None = None, cache_size: int = 32) -> ModelBundle:
        """Load every shipped asset (and the official ones in ``model_dir``) for use on ``device``."""
        bundle = cls(device=str(resolve_device(device)), model_dir=model_dir, scene_cache=SceneCache(cache_size),
                     loaded=True)
        bundle.bodies = BodyModels(model_dir=model_dir, device=bundle.device)
        for asset in bundle.bodies.assets.values():  # cheap: files are hashed, no torch model is built here
            d = body_registry.describe(asset)
            bundle.assets.append(AssetInfo(d["id"], d["kind"], d["provenance"], d["path"], d["sha256"], d["licence"]))
        return bundle

    def readiness(self) -> dict[str, bool]:
        """Named readiness checks; the service is ready when all are true."""
        return {"models_loaded": self.loaded, "ray_engine": ray_engine_works()}

    def describe(self) -> list[dict]:
        return [a.as_dict() for a in self.assets]
