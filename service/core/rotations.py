"""Rotation representations used by the networks: axis-angle, matrices and the two 6D conventions.

CGrasp, GrabNet's RefineNet and CReach store a rotation as 6 numbers, but not the same 6 numbers:

* **CGrasp / RefineNet** ("column" 6D): the first two *columns* of R, written as a row-major 3x2 matrix, so the
  six values are (R00, R01, R10, R11, R20, R21). Decoding reshapes to 3x2, orthonormalises column 0 then column 1
  (Gram-Schmidt) and stacks b1, b2, b3 = b1 x b2 as the *columns* of R.
* **CReach** ("row" 6D, pytorch3d's convention): the first two *rows* of R, (R00, R01, R02, R10, R11, R12).
  Decoding orthonormalises a1 = x[:3] then a2 = x[3:] and stacks b1, b2, b3 as the *rows* of R.

The two are transposes of each other: ``cgrasp_6d(R) == creach_6d(R.T)`` up to ordering, so mixing them up gives
a valid but wrong rotation; use the function named after the network. Every function here works on torch tensors
with any leading batch shape; numpy arrays are accepted too and come back as numpy arrays.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import torch

ArrayT = TypeVar("ArrayT", torch.Tensor, np.ndarray)

# Mirror through the x = 0 plane (DESIGN §3: left hands and left reaches).
MIRROR_X = np.diag([-1.0, 1.0, 1.0])

_EPS = 1e-8


def _numpy_in_numpy_out(fn: Callable[..., torch.Tensor]) -> Callable[..., ArrayT]:
    """Let a torch implementation accept numpy input (float64 kept) and hand back numpy output."""

    @functools.wraps(fn)
    def wrapper(x, *args, **kwargs):
        if isinstance(x, np.ndarray):
            out = fn(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64)), *args, **kwargs)
            return out.numpy()
        return fn(x, *args, **kwargs)

    return wrapper


def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(_EPS)


# ----------------------------------------------------------------------------------------------------------------
# 6D conventions
# ----------------------------------------------------------------------------------------------------------------

def _gram_schmidt(a1: torch.Tensor, a2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Orthonormal b1, b2, b3 = b1 × b2 from two 3-vectors [..., 3]."""
    b1 = _normalize(a1)
    b2 = _normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1)
    return b1, b2, torch.linalg.cross(b1, b2, dim=-1)


@_numpy_in_numpy_out
def cgrasp_6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """CGrasp/RefineNet 6D [..., 6] → rotation matrices [..., 3, 3] (columns = Gram-Schmidt of the 3x2 columns)."""
    m = x.reshape(*x.shape[:-1], 3, 2)
    return torch.stack(_gram_schmidt(m[..., 0], m[..., 1]), dim=-1)


@_numpy_in_numpy_out
def matrix_to_cgrasp_6d(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] → CGrasp/RefineNet 6D [..., 6]: ``R[..., :, :2]`` flattened row-major."""
    return r[..., :, :2].reshape(*r.shape[:-2], 6)


@_numpy_in_numpy_out
def creach_6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """CReach 6D [..., 6] → rotation matrices [..., 3, 3] (rows = Gram-Schmidt of x[:3], x[3:]; pytorch3d)."""
    return torch.stack(_gram_schmidt(x[..., :3], x[..., 3:6]), dim=-2)


@_numpy_in_numpy_out
def matrix_to_creach_6d(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] → CReach 6D [..., 6]: the first two rows, ``R[..., :2, :]`` flattened."""
    return r[..., :2, :].reshape(*r.shape[:-2], 6)


# ----------------------------------------------------------------------------------------------------------------
# Axis-angle
# ----------------------------------------------------------------------------------------------------------------

@_numpy_in_numpy_out
def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Axis-angle [..., 3] (angle = norm, radians) → rotation matrices [..., 3, 3] by Rodrigues' formula.

    Near zero the sin/cos ratios use their Taylor series, so the result and its gradient stay finite at aa = 0.
    """
    theta2 = (aa * aa).sum(-1, keepdim=True)
    theta = theta2.clamp_min(1e-24).sqrt()
    small = theta2 < 1e-8
    sin_t, cos_t = torch.sin(theta), torch.cos(theta)
    safe_theta = torch.where(small, torch.ones_like(theta), theta)
    safe_theta2 = torch.where(small, torch.ones_like(theta2), theta2)
    a = torch.where(small, 1.0 - theta2 / 6.0, sin_t / safe_theta)            # sin(t)/t
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - cos_t) / safe_theta2)  # (1-cos t)/t^2
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*aa.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(k)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


@_numpy_in_numpy_out
def matrix_to_quaternion(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] → unit quaternions [..., 4] as (w, x, y, z) with w ≥ 0 (Shepperd's method)."""
    m00, m01, m02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    m10, m11, m12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    m20, m21, m22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    # Four candidate solutions; pick, per matrix, the one with the largest (best-conditioned) diagonal term.
    t = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
    s = t.clamp_min(1e-12).sqrt() * 2.0  # = 4 * the chosen component
    cands = torch.stack([
        torch.stack([s[..., 0] / 4, (m21 - m12) / s[..., 0], (m02 - m20) / s[..., 0], (m10 - m01) / s[..., 0]], -1),
        torch.stack([(m21 - m12) / s[..., 1], s[..., 1] / 4, (m01 + m10) / s[..., 1], (m02 + m20) / s[..., 1]], -1),
        torch.stack([(m02 - m20) / s[..., 2], (m01 + m10) / s[..., 2], s[..., 2] / 4, (m12 + m21) / s[..., 2]], -1),
        torch.stack([(m10 - m01) / s[..., 3], (m02 + m20) / s[..., 3], (m12 + m21) / s[..., 3], s[..., 3] / 4], -1),
    ], dim=-2)
    best = t.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = torch.where(q[..., :1] < 0, -q, q)
    return _normalize(q)


@_numpy_in_numpy_out
def quaternion_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions [..., 4] (w, x, y, z) → axis-angle [..., 3] with angle in [0, π]."""
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    sin_half = v.norm(dim=-1)
    angle = 2.0 * torch.atan2(sin_half, w)
    small = sin_half < 1e-7
    # angle / sin(angle/2) = 2 asin(s) / s → 2 + s²/3 as s = sin(angle/2) → 0
    safe = torch.where(small, torch.ones_like(sin_half), sin_half)
    factor = torch.where(small, 2.0 + sin_half**2 / 3.0, angle / safe)
    return v * factor[..., None]


@_numpy_in_numpy_out
def matrix_to_axis_angle(r: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] → axis-angle [..., 3] (angle in [0, π]), via quaternions; stable near 0 and π."""
    return quaternion_to_axis_angle(matrix_to_quaternion(r))


# ----------------------------------------------------------------------------------------------------------------
# Other helpers
# ----------------------------------------------------------------------------------------------------------------

@_numpy_in_numpy_out
def euler_xyz_degrees_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """CGrasp's ``euler``: degrees applied about fixed x, then y, then z, i.e. R = Rz·Ry·Rx; [..., 3] → [..., 3, 3]."""
    rad = torch.deg2rad(angles)
    cx, cy, cz = torch.cos(rad).unbind(-1)
    sx, sy, sz = torch.sin(rad).unbind(-1)
    one, zero = torch.ones_like(cx), torch.zeros_like(cx)

    def mat(*entries: torch.Tensor) -> torch.Tensor:
        return torch.stack(entries, -1).reshape(*angles.shape[:-1], 3, 3)

    rx = mat(one, zero, zero, zero, cx, -sx, zero, sx, cx)
    ry = mat(cy, zero, sy, zero, one, zero, -sy, zero, cy)
    rz = mat(cz, -sz, zero, sz, cz, zero, zero, zero, one)
    return rz @ ry @ rx


@_numpy_in_numpy_out
def mirror_matrix(r: torch.Tensor) -> torch.Tensor:
    """Conjugate rotations by the x-mirror, M·R·M with M = diag(-1, 1, 1) (left ↔ right, DESIGN §3)."""
    m = torch.tensor([-1.0, 1.0, 1.0], dtype=r.dtype, device=r.device)
    return r * m[:, None] * m[None, :]


@_numpy_in_numpy_out
def mirror_axis_angle(aa: torch.Tensor) -> torch.Tensor:
    """The axis-angle form of M·R·M: (x, y, z) → (x, -y, -z)."""
    m = torch.tensor([1.0, -1.0, -1.0], dtype=aa.dtype, device=aa.device)
    return aa * m


@_numpy_in_numpy_out
def geodesic_angle(r1: torch.Tensor, r2: torch.Tensor) -> torch.Tensor:
    """Angle in radians of the relative rotation r1ᵀ·r2, [..., 3, 3] x2 → [...]; used by tests and metrics."""
    if isinstance(r2, np.ndarray):
        r2 = torch.from_numpy(np.asarray(r2, dtype=np.float64)).to(r1.dtype)
    rel = r1.transpose(-1, -2) @ r2
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.arccos(cos)


@_numpy_in_numpy_out
def shortest_arc(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The smallest rotations taking unit directions a [..., 3] to unit directions b [..., 3] → [..., 3, 3]: about
    a × b by the angle between them (an exactly opposite pair, whose axis is not defined, gives the identity)."""
    if isinstance(b, np.ndarray):
        b = torch.from_numpy(np.asarray(b, dtype=np.float64)).to(a.dtype)
    axis = torch.linalg.cross(a, b, dim=-1)
    angle = torch.atan2(axis.norm(dim=-1), (a * b).sum(-1))
    return axis_angle_to_matrix(axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12) * angle[..., None])


def unwrap_axis_angle(aa: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Of the axis-angle vectors of the same rotations as ``aa`` (angle in [0, π]), the ones nearest ``ref``: the
    angle shifted by a multiple of 2π along the same axis, so a parameter does not jump between equivalents."""
    angle = aa.norm(dim=-1, keepdim=True)
    axis = aa / angle.clamp_min(1e-12)
    cands = torch.stack([aa, aa - 2 * np.pi * axis, aa + 2 * np.pi * axis], -2)  # [..., 3, 3]
    best = ((cands - ref[..., None, :]) ** 2).sum(-1).argmin(-1)
    return torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 3)).squeeze(-2)


def random_rotation_matrices(n: int, generator: torch.Generator | None = None,
                             dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """n rotation matrices uniform on SO(3) (normalised Gaussian quaternions), for tests and data synthesis."""
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    q = _normalize(q)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1).reshape(n, 3, 3)
