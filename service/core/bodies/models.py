"""SMPL-X bodies and MANO hands as torch modules, built by the ``smplx`` library from an asset (stand-in or official).

Both wrappers run a batched forward for any batch size: parameters that are not given are zeros of the batch size
of the ones that are, so one constructed model serves every batch. Conventions are the service's (DESIGN §3):
axis-angle, ``use_pca=False``, ``flat_hand_mean=True``, 10 betas, 10 expression coefficients.

For the stand-in SMPL-X the ``smplx`` library's hard-coded extra-joint vertex ids (nose, eyes, ears, toes, heels,
fingertips, which index the licensed mesh) are replaced with the annotated ones of the stand-in mesh.
"""

from __future__ import annotations

import threading
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike

from service.core.bodies.assets import BodyAsset, load_annotations, read_mano_pkl
from service.core.bodies.joints import EXTRA_JOINT_KEYS, MANO_PARENTS, SMPLX_PARENTS
from service.core.bodies.layout import MANO_PARAMS, SMPLX_PARAMS


@dataclass
class BodyOutput:
    vertices: torch.Tensor  # [B,V,3]
    joints: torch.Tensor  # [B,J,3]: 55 (SMPL-X) or 16 (MANO) regressed joints, then the vertex joints
    full_pose: torch.Tensor  # [B, 3*num_joints] axis-angle, in the model's joint order


def _as_tensor(x, dtype, device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(dtype=dtype, device=device)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def _fill(params: dict, spec: dict[str, int], dtype, device) -> tuple[dict[str, torch.Tensor], int]:
    unknown = set(params) - set(spec)
    if unknown:
        raise ValueError(f"unknown parameters: {sorted(unknown)}")
    given = {k: _as_tensor(v, dtype, device) for k, v in params.items() if v is not None}
    for k, v in given.items():
        if v.ndim == 1:
            given[k] = v = v[None]
        if v.ndim != 2 or v.shape[1] != spec[k]:
            raise ValueError(f"{k} must have shape [B, {spec[k]}], got {tuple(v.shape)}")
    batch = max((v.shape[0] for v in given.values()), default=1)
    out = {}
    for k, n in spec.items():
        v = given.get(k)
        if v is None:
            v = torch.zeros(batch, n, dtype=dtype, device=device)
        elif v.shape[0] != batch:
            if v.shape[0] != 1:
                raise ValueError(f"{k} has batch {v.shape[0]}, others {batch}")
            v = v.expand(batch, -1)
        out[k] = v
    return out, batch


class _SmplxLibraryModel(torch.nn.Module):
    """Common ground of the wrappers: one ``smplx`` model in ``self.model``."""

    model: torch.nn.Module

    @property
    def device(self) -> torch.device:
        return self.model.v_template.device

    @property
    def dtype(self) -> torch.dtype:
        return self.model.v_template.dtype


class SmplxBody(_SmplxLibraryModel):
    """A SMPL-X body model of one asset (gender fixed by the asset)."""

    def __init__(self, asset: BodyAsset, device: str | torch.device = "cpu", dtype=torch.float32):
        super().__init__()
        import smplx

        if asset.kind != "smplx":
            raise ValueError(f"{asset.id} is not a SMPL-X asset")
        self.asset = asset
        with warnings.catch_warnings(), _quiet():
            warnings.simplefilter("ignore")
            self.model = smplx.create(str(asset.root), model_type="smplx", gender=asset.variant, num_betas=10,
                                      num_expression_coeffs=10, ext=asset.path.suffix[1:], use_pca=False,
                                      flat_hand_mean=True, batch_size=1, dtype=dtype)
        if asset.provenance == "standin":
            ann = load_annotations(asset)["smplx"]["extra_joint_vertices"]
            ids = torch.tensor([ann[k] for k, _ in EXTRA_JOINT_KEYS], dtype=torch.long)
            self.model.vertex_joint_selector.extra_joints_idxs = ids
        _untouched_if_zero(self.model, "posedirs")
        self.model.to(device)
        self._lock = threading.Lock()
        self.faces = np.asarray(self.model.faces, dtype=np.int64)
        self.parents = SMPLX_PARENTS

    def forward(self, **params: ArrayLike | None) -> BodyOutput:
        """Pose the body; every parameter optional, [B, n] or [n] (see ``SMPLX_PARAMS``)."""
        p, batch = _fill(params, SMPLX_PARAMS, self.dtype, self.device)
        with self._lock:
            # smplx repeats its static landmark coordinates by the construction batch size: keep it in step
            self.model.batch_size = batch
            out = self.model(return_full_pose=True, **p)
        return BodyOutput(out.vertices, out.joints, out.full_pose)

    def rest_joints(self, betas: ArrayLike | None = None) -> torch.Tensor:
        """The 55 regressed joints of the shaped, unposed body [B,55,3]."""
        p, _ = _fill({"betas": betas}, {"betas": 10}, self.dtype, self.device)
        from smplx.lbs import blend_shapes, vertices2joints

        v = self.model.v_template + blend_shapes(p["betas"], self.model.shapedirs)
        return vertices2joints(self.model.J_regressor, v)


def _untouched_if_zero(model: torch.nn.Module, name: str) -> None:
    """Replace an all-zero buffer (the stand-in bodies' pose blend shapes: 76 MiB of zeros for SMPL-X) by zeros the
    process never writes: a calloc'd array, whose pages the kernel maps to its one zero page, so reading them (every
    forward's blend-shape product, the same product as before) costs no resident memory."""
    buf = getattr(model, name)
    if buf.device.type == "cpu" and not bool(buf.any()):
        dtype = {torch.float32: np.float32, torch.float64: np.float64}.get(buf.dtype)
        if dtype is not None:
            setattr(model, name, torch.from_numpy(np.zeros(tuple(buf.shape), dtype=dtype)))


def _fix_official_left_shapedirs(left, right) -> None:
    """The licensed MANO_LEFT has its x shape directions flipped (a known flaw of the release): flip them back."""
    if torch.sum(torch.abs(left.shapedirs[:, 0, :] - right.shapedirs[:, 0, :])) < 1:
        left.shapedirs[:, 0, :] *= -1


class ManoHand(_SmplxLibraryModel):
    """A MANO hand model of one asset (side fixed by the asset)."""

    def __init__(self, asset: BodyAsset, device: str | torch.device = "cpu", dtype=torch.float32,
                 right_asset: BodyAsset | None = None):
        super().__init__()
        import smplx
        from smplx.utils import Struct

        if asset.kind != "mano":
            raise ValueError(f"{asset.id} is not a MANO asset")
        self.asset = asset
        data = read_mano_pkl(asset.path)  # chumpy-free, for official and stand-in files alike
        with warnings.catch_warnings(), _quiet():
            warnings.simplefilter("ignore")
            self.model = smplx.create(str(asset.root), model_type="mano", is_rhand=asset.variant == "right",
                                      data_struct=Struct(**data), use_pca=False, num_pca_comps=45,
                                      flat_hand_mean=True, batch_size=1, dtype=dtype)
            if asset.provenance == "official" and asset.variant == "left" and right_asset is not None:
                right = smplx.create(str(right_asset.root), model_type="mano", is_rhand=True,
                                     data_struct=Struct(**read_mano_pkl(right_asset.path)), use_pca=False,
                                     num_pca_comps=45, flat_hand_mean=True, dtype=dtype)
                _fix_official_left_shapedirs(self.model, right)
        _untouched_if_zero(self.model, "posedirs")
        self.model.to(device)
        self.faces = np.asarray(self.model.faces, dtype=np.int64)
        self.parents = MANO_PARENTS
        self.side = asset.variant

    def forward(self, **params: ArrayLike | None) -> BodyOutput:
        """Pose the hand; every parameter optional, [B, n] or [n] (see ``MANO_PARAMS``)."""
        p, _ = _fill(params, MANO_PARAMS, self.dtype, self.device)
        out = self.model(return_full_pose=True, **p)
        return BodyOutput(out.vertices, out.joints, out.full_pose)


class _quiet:
    """Silence the smplx MANO constructor's print about 10 shape coefficients."""

    def __enter__(self):
        import contextlib
        import io

        self._cm = contextlib.redirect_stdout(io.StringIO())
        self._cm.__enter__()

    def __exit__(self, *exc):
        return self._cm.__exit__(*exc)
