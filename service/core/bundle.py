"""The ModelBundle: everything a process loads once (assets, networks, caches) and passes down explicitly."""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from service.core.bodies import registry as body_registry
from service.core.bodies.registry import BodyModels
from service.core.cache import DiskCache, LRUCache
from service.core.checksums import sha256_file
from service.core.errors import ModelUnavailable
from service.core.geometry.raycast import RayCaster
from service.core.paths import CHECKPOINT_DIR, REPO_ROOT

if TYPE_CHECKING:
    import torch


def ray_engine_works() -> bool:
    """True when Embree answers a one-triangle query correctly."""
    tri = trimesh.Trimesh([[0, 0, 1], [1, 0, 1], [0, 1, 1]], [[0, 1, 2]], process=False)
    try:
        return bool(RayCaster(tri).any_hit(np.array([0.2, 0.2, 0.0]), np.array([[0.0, 0.0, 1.0]]))[0])
    except Exception:
        return False



# name -> (official file name in GRASP_MODEL_DIR or None, "module:loader" returning (net, LoadReport))
NETWORKS: dict[str, tuple[str | None, str]] = {
    "cgrasp": ("cgrasp.pt", "service.core.nets.cgrasp:load_cgrasp"),
    "cgrasp_baseline": (None, "service.core.nets.cgrasp:load_cgrasp"),
    "refinenet": ("refinenet.pt", "service.core.nets.refinenet:load_refinenet"),
    "creach": ("creach.pt", "service.core.nets.creach:load_creach"),
}


# modules a network needs only to be trained (the cVAEs' encoders): a service process drops them after loading
TRAINING_ONLY: dict[str, tuple[str, ...]] = {
    "cgrasp": ("enc_bn0", "enc_bn1", "enc_rb1", "enc_rb2", "enc_mu", "enc_var"),
    "cgrasp_baseline": ("enc_bn0", "enc_bn1", "enc_rb1", "enc_rb2", "enc_mu", "enc_var"),
    "creach": ("enc_bn1", "enc_rb1", "enc_rb2", "enc_rb3", "enc_mu", "enc_var"),
}


def network_path(name: str, model_dir: Path | None = None, checkpoint_dir: Path = CHECKPOINT_DIR) -> tuple[Path,
                                                                                                            str]:
    """Where network ``name`` comes from: an official file in ``model_dir`` wins over the shipped checkpoint."""
    official, _ = NETWORKS[name]
    if model_dir is not None and official and (Path(model_dir) / official).is_file():
        return Path(model_dir) / official, "official"
    return checkpoint_dir / f"{name}.pt", "standin"




def public_path(path: str | Path, model_dir: Path | None = None) -> str:
    """A path fit to show clients and record in reports: relative to the repository, or ``$GRASP_MODEL_DIR/…`` for a
    user-supplied file; never the server's absolute layout (else only the file name)."""
    p = Path(path).resolve()
    roots = [(REPO_ROOT, "")] + ([(Path(model_dir).resolve(), "$GRASP_MODEL_DIR/")] if model_dir else [])
    for root, prefix in sorted(roots, key=lambda r: -len(r[0].parts)):
        if p.is_relative_to(root):
            return prefix + p.relative_to(root).as_posix()
    return p.name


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
    """Loaded once per process (API server or worker).

    Torch comes in with the first use of :attr:`device` (a network, a body model): a process that only validates
    meshes and casts rays, as an API serving jobs does, never imports it."""

    device_setting: str = "cpu"  # GRASP_DEVICE as given; :attr:`device` resolves it
    model_dir: Path | None = None
    scene_cache: LRUCache = field(default_factory=LRUCache)
    assets: list[AssetInfo] = field(default_factory=list)
    loaded: bool = False
    bodies: BodyModels | None = None  # SMPL-X / MANO models by asset id, built on first use
    checkpoint_dir: Path = CHECKPOINT_DIR
    # data core modules derive once per object or asset (grasping: prepared objects, hand specs), LRU by key
    derived: LRUCache = field(default_factory=lambda: LRUCache(64), repr=False)
    # grids and prepared objects kept across processes and restarts (GRASP_DATA_DIR/cache), None: not kept
    disk_cache: DiskCache | None = field(default=None, repr=False)
    # repaired receptacle meshes by the content of the arrays they came from, for as long as a cached scene holds
    # them: a worker's job on a scene it has seen skips the repair (and the memory stays the scene cache's)
    scene_meshes: weakref.WeakValueDictionary = field(default_factory=weakref.WeakValueDictionary, repr=False)
    inference_only: bool = False  # networks without their training-only modules (a service process's bundle)
    torch_threads: int = 0  # positive: this process's torch intra-op threads, set when torch comes in
    _device: str | None = field(default=None, repr=False)
    _networks: dict = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _device_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @classmethod
    def load(cls, *, device: str = "auto", model_dir: Path | None = None, cache_size: int = 32,
             torch_threads: int = 0, disk_cache: DiskCache | None = None,
             inference_only: bool = False, scene_cache_mb: int = 0, defer_torch: bool = False) -> ModelBundle:
        """Find and hash every shipped asset (and the official ones in ``model_dir``) for use on ``device``; a
        positive ``torch_threads`` sets this process's torch intra-op threads (``GRASP_TORCH_THREADS``);
        ``disk_cache`` keeps built grids and prepared objects across processes; ``inference_only`` drops the networks'
        training-only modules (:data:`TRAINING_ONLY`) once loaded; a positive ``scene_cache_mb`` bounds the scenes
        kept in memory by their resident size too (the disk cache keeps the rest). ``defer_torch`` leaves torch (the
        device, the threads) to the first use of :attr:`device`; else they are set here."""
        scenes = LRUCache(cache_size, max_bytes=scene_cache_mb << 20, sizeof=lambda scene: scene.nbytes())
        bundle = cls(device_setting=device, model_dir=model_dir, scene_cache=scenes, loaded=True,
                     disk_cache=disk_cache, inference_only=inference_only, torch_threads=torch_threads)
        bundle.bodies = BodyModels(model_dir=model_dir, device=lambda: bundle.device)
        for asset in bundle.bodies.assets.values():  # cheap: files are hashed, no torch model is built here
            d = body_registry.describe(asset)
            bundle.assets.append(AssetInfo(d["id"], d["kind"], d["provenance"], public_path(d["path"], model_dir),
                                           d["sha256"], d["licence"]))
        for name in NETWORKS:
            path, provenance = network_path(name, model_dir, bundle.checkpoint_dir)
            if path.is_file():
                bundle.assets.append(AssetInfo(f"{provenance}-{name.replace('_', '-')}", "network", provenance,
                                               public_path(path, model_dir), {path.name: sha256_file(path)}))
        if not defer_torch:
            bundle.device  # noqa: B018 (resolves it, with torch and its threads)
        return bundle

    @property
    def device(self) -> str:
        """The torch device, resolved from :attr:`device_setting` on first use (``auto``: a CUDA GPU when torch sees
        one); that first use imports torch and sets the process's torch threads."""
        if self._device is None:
            with self._device_lock:
                if self._device is None:
                    from service.core.device import resolve_device

                    if self.torch_threads > 0:
                        import torch

                        torch.set_num_threads(self.torch_threads)
                    self._device = str(resolve_device(self.device_setting))
        return self._device

    @property
    def torch_loaded(self) -> bool:
        """Whether :attr:`device` was resolved (torch is in the process)."""
        return self._device is not None

    def network(self, name: str) -> torch.nn.Module:
        """The network ``name`` (see ``NETWORKS``), loaded strictly on first use and kept; eval mode, on the
        bundle's device. Raises :class:`ModelUnavailable` when no checkpoint is there."""
        with self._lock:
            if name not in self._networks:
                import importlib

                path, _ = network_path(name, self.model_dir, self.checkpoint_dir)
                if not path.is_file():
                    raise ModelUnavailable(f"no checkpoint for the {name} network (looked for {path.name})",
                                           details={"network": name})
                module, func = NETWORKS[name][1].split(":")
                net, _report = getattr(importlib.import_module(module), func)(path)
                if self.inference_only:
                    for module_name in TRAINING_ONLY.get(name, ()):
                        setattr(net, module_name, None)
                self._networks[name] = net.to(self.device).eval()
            return self._networks[name]

    def readiness(self) -> dict[str, bool]:
        """Named readiness checks; the service is ready when all are true."""
        return {"models_loaded": self.loaded, "ray_engine": ray_engine_works()}

    def describe(self) -> list[dict]:
        return [a.as_dict() for a in self.assets]
