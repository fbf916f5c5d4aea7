"""Body assets by id: the shipped stand-in (``standin-*``) and the user's licensed files (``official-*``).

Ids: ``{provenance}-smplx-{neutral|female|male}`` and ``{provenance}-mano-{right|left}``. The stand-in lives in
``models/bodies/standin`` (built by ``grasp-service build-assets``); official files are looked up in
``GRASP_MODEL_DIR`` with the layout ``smplx.create`` expects: ``<dir>/smplx/SMPLX_NEUTRAL.npz`` (or ``.pkl``),
``<dir>/mano/MANO_RIGHT.pkl``. Official MANO pickles contain chumpy objects: :func:`read_mano_pkl` reads them
without chumpy (a restricted unpickler that turns chumpy arrays into numpy); nothing else is ever unpickled.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from service.core.errors import CoreError
from service.core.paths import STANDIN_DIR

GENDERS = ("neutral", "female", "male")
SIDES = ("right", "left")
STANDIN_LICENCE = "Apache-2.0 (built from anny: Apache-2.0 code, CC0 MakeHuman assets)"
OFFICIAL_LICENCE = "user-supplied licensed files (SMPL-X / MANO licences)"


class UnknownAsset(CoreError):
    """An asset id that is not available (not shipped, or no such official file in GRASP_MODEL_DIR)."""

    code = "unknown_asset"


@dataclass(frozen=True)
class BodyAsset:
    """One loadable body or hand model file."""

    id: str
    kind: str  # "smplx" | "mano"
    provenance: str  # "standin" | "official"
    variant: str  # gender for smplx, side for mano
    path: Path  # the model file
    root: Path  # the directory smplx.create takes (it appends smplx/ or mano/)
    annotations: Path | None = None
    licence: str = ""
    extra_files: tuple[Path, ...] = field(default_factory=tuple)

    @property
    def files(self) -> tuple[Path, ...]:
        return (self.path, *self.extra_files, *((self.annotations,) if self.annotations else ()))


def _standin_assets(root: Path) -> list[BodyAsset]:
    out = []
    ann = root / "annotations.json"
    for g in GENDERS:
        p = root / "smplx" / f"SMPLX_{g.upper()}.npz"
        if p.is_file():
            out.append(BodyAsset(f"standin-smplx-{g}", "smplx", "standin", g, p, root, ann, STANDIN_LICENCE))
    for s in SIDES:
        p = root / "mano" / f"MANO_{s.upper()}.pkl"
        if p.is_file():
            out.append(BodyAsset(f"standin-mano-{s}", "mano", "standin", s, p, root, ann, STANDIN_LICENCE))
    return out


def _official_assets(model_dir: Path) -> list[BodyAsset]:
    out = []
    for g in GENDERS:
        for ext in ("npz", "pkl"):
            p = model_dir / "smplx" / f"SMPLX_{g.upper()}.{ext}"
            if p.is_file():
                out.append(BodyAsset(f"official-smplx-{g}", "smplx", "official", g, p, model_dir, None,
                                     OFFICIAL_LICENCE))
                break
    for s in SIDES:
        p = model_dir / "mano" / f"MANO_{s.upper()}.pkl"
        if p.is_file():
            out.append(BodyAsset(f"official-mano-{s}", "mano", "official", s, p, model_dir, None, OFFICIAL_LICENCE))
    return out


def discover(model_dir: Path | None = None, standin_dir: Path = STANDIN_DIR) -> list[BodyAsset]:
    """Every body asset available: the stand-in ones, then the official ones found in ``model_dir``."""
    assets = _standin_assets(Path(standin_dir))
    if model_dir is not None and Path(model_dir).is_dir():
        assets += _official_assets(Path(model_dir))
    return assets


def find(asset_id: str, model_dir: Path | None = None, standin_dir: Path = STANDIN_DIR) -> BodyAsset:
    for a in discover(model_dir, standin_dir):
        if a.id == asset_id:
            return a
    known = [a.id for a in discover(model_dir, standin_dir)]
    raise UnknownAsset(f"unknown body asset {asset_id!r}; available: {known}")


@lru_cache(maxsize=8)
def _read_json(path: Path, mtime: float) -> dict:
    return json.loads(path.read_text())


def load_annotations(asset: BodyAsset) -> dict:
    """The annotations.json of a stand-in asset set (official assets carry none here)."""
    if asset.annotations is None or not asset.annotations.is_file():
        raise UnknownAsset(f"no annotations for {asset.id}")
    return _read_json(asset.annotations, asset.annotations.stat().st_mtime)


def model_card(root: Path = STANDIN_DIR) -> dict:
    p = Path(root) / "model_card.json"
    return _read_json(p, p.stat().st_mtime) if p.is_file() else {}


# --------------------------------------------------------------------------------------------------------------
# MANO pickles without chumpy

class _ChumpyArray:
    """Stands in for any chumpy class while unpickling; keeps the pickled state."""

    def __init__(self, *args, **kwargs):
        self._args = args
        self._state = kwargs or {}

    def __setstate__(self, state):
        self._state = state

    def to_numpy(self) -> np.ndarray:
        st = self._state if isinstance(self._state, dict) else {}
        for key in ("x", "_x", "a"):
            if key in st:
                val = st[key]
                return _to_plain(val)
        if self._args:
            return np.asarray(self._args[0])
        raise ValueError("chumpy object without a value array")


_ALLOWED = {
    ("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"), ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"), ("copy_reg", "_reconstructor"), ("copyreg", "_reconstructor"),
    ("_codecs", "encode"),
    *((mod, name) for mod in ("__builtin__", "builtins")
      for name in ("object", "set", "frozenset", "slice", "complex", "bytearray")),
}


class _MANOUnpickler(pickle.Unpickler):
    """Allows numpy arrays, scipy sparse matrices and (stubbed) chumpy objects; refuses everything else."""

    def find_class(self, module: str, name: str) -> type:
        if module.split(".")[0] == "chumpy":
            return _ChumpyArray
        if module.startswith("scipy.sparse"):
            import scipy.sparse

            if hasattr(scipy.sparse, name):
                return getattr(scipy.sparse, name)
        if (module, name) in _ALLOWED:
            if module in ("copy_reg", "copyreg"):
                import copyreg

                return copyreg._reconstructor
            if module in ("__builtin__", "builtins"):
                import builtins

                return getattr(builtins, name)
            if module == "_codecs":
                import codecs

                return codecs.encode
            import importlib

            try:
                return getattr(importlib.import_module(module), name)
            except (ImportError, AttributeError):
                return getattr(importlib.import_module(module.replace("numpy.core", "numpy._core")), name)
        raise pickle.UnpicklingError(f"refusing to unpickle {module}.{name} from a MANO file")


def _to_plain(val):
    if isinstance(val, _ChumpyArray):
        return val.to_numpy()
    if "scipy.sparse" in type(val).__module__:
        return val
    if isinstance(val, np.ndarray | list | tuple) and not isinstance(val, str):
        return np.asarray(val)
    return val


def read_mano_pkl(path: Path) -> dict:
    """A MANO ``.pkl`` (official with chumpy objects, or plain) as a dict of numpy arrays / sparse matrices."""
    with open(path, "rb") as fh:
        raw = _MANOUnpickler(fh, encoding="latin1").load()
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: not a MANO model dict")
    return {k: _to_plain(v) for k, v in raw.items()}
