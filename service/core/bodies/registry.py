"""The body assets a process has: their ``GET /v1/models`` descriptions and their torch models, built on first use."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from service.core.bodies import assets as body_assets
from service.core.bodies.assets import BodyAsset
from service.core.checksums import cached_sha256_file

if TYPE_CHECKING:
    from service.core.bodies.models import ManoHand, SmplxBody


def describe(asset: BodyAsset) -> dict:
    """What ``GET /v1/models`` lists for one body asset."""
    return {
        "id": asset.id,
        "kind": f"body:{asset.kind}",
        "provenance": asset.provenance,
        "path": str(asset.path),
        "sha256": {p.name: cached_sha256_file(p) for p in asset.files if p.is_file()},
        "licence": asset.licence,
    }


class BodyModels:
    """Asset id -> SmplxBody / ManoHand, each constructed once (thread-safe), on first use, on ``device`` (or the
    device a callable names then: a bundle's, resolved with torch when the first model is built)."""

    def __init__(self, model_dir: Path | None = None, device: str | Callable[[], str] = "cpu",
                 standin_dir: Path = body_assets.STANDIN_DIR) -> None:
        self.model_dir = model_dir
        self._device = device
        self.standin_dir = standin_dir
        self.assets = {a.id: a for a in body_assets.discover(model_dir, standin_dir)}
        self._models: dict[str, object] = {}
        self._lock = threading.Lock()

    @property
    def device(self) -> str:
        return self._device() if callable(self._device) else self._device

    def ids(self) -> list[str]:
        return list(self.assets)

    def asset(self, asset_id: str) -> BodyAsset:
        if asset_id not in self.assets:
            raise body_assets.UnknownAsset(f"unknown body asset {asset_id!r}; available: {self.ids()}")
        return self.assets[asset_id]

    def get(self, asset_id: str) -> SmplxBody | ManoHand:
        from service.core.bodies.models import ManoHand, SmplxBody

        asset = self.asset(asset_id)
        with self._lock:
            if asset_id not in self._models:
                if asset.kind == "smplx":
                    self._models[asset_id] = SmplxBody(asset, device=self.device)
                else:
                    right = self.assets.get(f"{asset.provenance}-mano-right")
                    self._models[asset_id] = ManoHand(asset, device=self.device, right_asset=right)
            return self._models[asset_id]

    def annotations(self, asset_id: str) -> dict:
        return body_assets.load_annotations(self.asset(asset_id))


def body_model_id(bodies: BodyModels, gender: str) -> str:
    """The SMPL-X asset of ``gender``: the official one when the deployment has it, else the stand-in."""
    from service.core.errors import CoreError

    if gender not in body_assets.GENDERS:
        raise CoreError(f"gender must be one of {', '.join(body_assets.GENDERS)}", field="gender",
                        code="invalid_gender")
    for prefix in ("official", "standin"):
        if f"{prefix}-smplx-{gender}" in bodies.assets:
            return f"{prefix}-smplx-{gender}"
    raise CoreError(f"no SMPL-X body of gender {gender!r} in this deployment", field="gender",
                    code="invalid_gender")
