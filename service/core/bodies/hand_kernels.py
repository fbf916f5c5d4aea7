"""MANO's forward, and its gradient, compiled (numba) for searches and steps that work on one grasp at a time.

The same linear-blend skinning as :class:`~service.core.bodies.lean_mano.SkinnedHand` (pose blend shapes included
where an asset has them), written as scalar loops over joints and vertices: the snap poses and scores tens of
thousands of candidate vertices per round, and the polish's gradient steps back-propagate through the kinematic tree,
where batched torch operations at batch sizes of 1–16 cost more in dispatch than in arithmetic. Everything is float64,
MANO's joint order (each joint's parent before it), axis-angle rotations.

Numba caches compiled functions per source file: a kernel elsewhere that inlines one of these keeps its cached copy
when only this file changes. After editing it, delete ``service/core/__pycache__/*.nb[ic]`` (a fresh checkout has
no cache).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from service.core.bodies.lean_mano import SkinnedHand
from service.core.cache import once_per


@dataclass(frozen=True)
class CompiledHand:
    """A hand's rest geometry as the kernels take it: rest vertices [V,3] and joints [J,3], parents [J], skinning
    weights as per-vertex lists of (joint, weight) ([V,W] each, padded with weight 0) and pose blend shapes per
    vertex ([V, 3, 9(J−1)]; [0, 3, 0] without them)."""

    rest_vertices: np.ndarray
    rest_joints: np.ndarray
    parents: np.ndarray
    weight_joints: np.ndarray
    weights: np.ndarray
    pose_dirs: np.ndarray

    def arrays(self) -> tuple:
        """The fields in the kernels' argument order."""
        return (self.rest_vertices, self.rest_joints, self.parents, self.weight_joints, self.weights, self.pose_dirs)


def compiled_hand(hand: SkinnedHand) -> CompiledHand:
    """The :class:`CompiledHand` of ``hand``, built once per hand."""

    def build() -> CompiledHand:
        if any(p >= k for k, p in enumerate(hand.parents) if k):
            raise ValueError("the compiled forward needs every joint's parent before it in the joint order")
        w = hand.lbs_weights
        width = int((w > 0).sum(1).max())
        wj = np.argsort(-w, axis=1, kind="stable")[:, :width]
        pd = hand.pose_dirs
        pd = (np.zeros((0, 3, 0)) if pd is None
              else np.ascontiguousarray(pd.reshape(pd.shape[0], -1, 3).transpose(1, 2, 0)))
        return CompiledHand(
            rest_vertices=hand.rest_vertices, rest_joints=hand.rest_joints,
            parents=np.asarray(hand.parents, dtype=np.int64), weight_joints=np.ascontiguousarray(wj),
            weights=np.ascontiguousarray(np.take_along_axis(w, wj, 1)), pose_dirs=pd)

    return once_per(hand, "compiled-hand", build)


@numba.njit(cache=True)
def rodrigues(ax: float, ay: float, az: float, r: np.ndarray) -> None:
    """R = cos θ·I + (sin θ/θ)·[ω]× + (2 sin²(θ/2)/θ²)·ωωᵀ into r [3, 3] (θ clamped at 1e-12)."""
    theta = np.sqrt(max(ax * ax + ay * ay + az * az, 1e-24))
    half = np.sin(0.5 * theta) / theta
    cos, a, bb = np.cos(theta), np.sin(theta) / theta, 2.0 * half * half
    w = (ax, ay, az)
    for i in range(3):
        for j in range(3):
            r[i, j] = bb * w[i] * w[j] + (cos if i == j else 0.0)
    r[0, 1] -= a * az
    r[0, 2] += a * ay
    r[1, 0] += a * az
    r[1, 2] -= a * ax
    r[2, 0] -= a * ay
    r[2, 1] += a * ax


@numba.njit(cache=True)
def pose_joints(go: np.ndarray, hp: np.ndarray, tr: np.ndarray, rest_joints: np.ndarray, parents: np.ndarray,
                rot: np.ndarray, glob: np.ndarray, pos: np.ndarray) -> None:
    """Local rotations rot [J,3,3], global rotations glob [J,3,3] and joint positions pos [J,3] of one pose."""
    rodrigues(go[0], go[1], go[2], rot[0])
    for k in range(1, len(parents)):
        rodrigues(hp[k - 1, 0], hp[k - 1, 1], hp[k - 1, 2], rot[k])
    glob[0] = rot[0]
    for r in range(3):
        pos[0, r] = rest_joints[0, r] + tr[r]
    for k in range(1, len(parents)):
        p = parents[k]
        for r in range(3):
            acc = pos[p, r]
            for c in range(3):
                glob[k, r, c] = (glob[p, r, 0] * rot[k, 0, c] + glob[p, r, 1] * rot[k, 1, c]
                                 + glob[p, r, 2] * rot[k, 2, c])
                acc += glob[p, r, c] * (rest_joints[k, c] - rest_joints[p, c])
            pos[k, r] = acc


@numba.njit(cache=True, inline="always")
def blended_rest(i: int, rest_vertices: np.ndarray, pose_dirs: np.ndarray,
                 rot: np.ndarray) -> tuple[float, float, float]:
    """Rest vertex i plus its pose blend shapes (Σ_j (R_j − I)·P_ij; none when the hand has none)."""
    vx, vy, vz = rest_vertices[i, 0], rest_vertices[i, 1], rest_vertices[i, 2]
    if pose_dirs.shape[0]:
        for k in range(1, rot.shape[0]):
            for r in range(3):
                for s in range(3):
                    feat = rot[k, r, s] - (1.0 if r == s else 0.0)
                    row = (k - 1) * 9 + r * 3 + s
                    vx += feat * pose_dirs[i, 0, row]
                    vy += feat * pose_dirs[i, 1, row]
                    vz += feat * pose_dirs[i, 2, row]
    return vx, vy, vz


@numba.njit(cache=True, inline="always")
def skin_vertex(i: int, rest_vertices: np.ndarray, rest_joints: np.ndarray, weight_joints: np.ndarray,
                weights: np.ndarray, pose_dirs: np.ndarray, rot: np.ndarray, glob: np.ndarray,
                pos: np.ndarray) -> tuple[float, float, float]:
    """Vertex i of the posed hand: LBS, with pose blend shapes where the hand has them."""
    vx, vy, vz = blended_rest(i, rest_vertices, pose_dirs, rot)
    ox, oy, oz = 0.0, 0.0, 0.0
    for m in range(weight_joints.shape[1]):
        w = weights[i, m]
        if w == 0.0:
            continue
        k = weight_joints[i, m]
        dx, dy, dz = vx - rest_joints[k, 0], vy - rest_joints[k, 1], vz - rest_joints[k, 2]
        ox += w * (pos[k, 0] + glob[k, 0, 0] * dx + glob[k, 0, 1] * dy + glob[k, 0, 2] * dz)
        oy += w * (pos[k, 1] + glob[k, 1, 0] * dx + glob[k, 1, 1] * dy + glob[k, 1, 2] * dz)
        oz += w * (pos[k, 2] + glob[k, 2, 0] * dx + glob[k, 2, 1] * dy + glob[k, 2, 2] * dz)
    return ox, oy, oz


@numba.njit(cache=True)
def posed_vertices(go: np.ndarray, hp: np.ndarray, tr: np.ndarray, rest_vertices: np.ndarray, rest_joints: np.ndarray,
                   parents: np.ndarray, weight_joints: np.ndarray, weights: np.ndarray, pose_dirs: np.ndarray,
                   rot: np.ndarray, glob: np.ndarray, pos: np.ndarray, out: np.ndarray) -> None:
    """All vertices of one pose (go [3], hp [15, 3], tr [3]) into out [V, 3]; rot, glob, pos take its joints."""
    pose_joints(go, hp, tr, rest_joints, parents, rot, glob, pos)
    for i in range(len(rest_vertices)):
        out[i, 0], out[i, 1], out[i, 2] = skin_vertex(i, rest_vertices, rest_joints, weight_joints, weights, pose_dirs,
                                                  rot, glob, pos)


@numba.njit(cache=True)
def rodrigues_backward(ax: float, ay: float, az: float, g: np.ndarray, out: np.ndarray) -> None:
    """Gradient of Σ g∘R(ω) with respect to ω = (ax, ay, az) into out [3] (g [3, 3]: the gradient of R; zero at
    θ below the 1e-12 clamp, as torch's autograd of :func:`rodrigues` gives it)."""
    t2 = ax * ax + ay * ay + az * az
    theta = np.sqrt(max(t2, 1e-24))
    half = np.sin(0.5 * theta) / theta
    sin, cos = np.sin(theta), np.cos(theta)
    a, bb = sin / theta, 2.0 * half * half
    w = (ax, ay, az)
    # R = cos θ·I + a·[ω]× + bb·ωωᵀ: Σ g∘[ω]× = ω·s; Σ g∘ωωᵀ = ωᵀgω
    s = (g[2, 1] - g[1, 2], g[0, 2] - g[2, 0], g[1, 0] - g[0, 1])
    w_s = ax * s[0] + ay * s[1] + az * s[2]
    w_g_w = 0.0
    for i in range(3):
        for j in range(3):
            w_g_w += w[i] * g[i, j] * w[j]
    trace = g[0, 0] + g[1, 1] + g[2, 2]
    d_a = (cos - a) / theta
    d_bb = 4.0 * half * (0.5 * np.cos(0.5 * theta) - half) / theta
    g_theta = d_a * w_s + d_bb * w_g_w - sin * trace
    scale = g_theta / theta if t2 > 1e-24 else 0.0
    for i in range(3):
        sym = 0.0
        for j in range(3):
            sym += (g[i, j] + g[j, i]) * w[j]
        out[i] = a * s[i] + bb * sym + scale * w[i]


@numba.njit(cache=True)
def params_backward(go: np.ndarray, hp: np.ndarray, rest_vertices: np.ndarray, rest_joints: np.ndarray,
                    parents: np.ndarray, weight_joints: np.ndarray, weights: np.ndarray, pose_dirs: np.ndarray,
                    rot: np.ndarray, glob: np.ndarray, grad_v: np.ndarray, d_glob: np.ndarray, d_pos: np.ndarray,
                    d_rot: np.ndarray, out: np.ndarray) -> None:
    """Back-propagate vertex gradients grad_v [V,3] of one pose (its joints rot, glob [J,3,3] from
    :func:`pose_joints`) to the parameters: out [3 + 3(J−1) + 3] = (go, hp flat, tr). d_glob, d_rot [J,3,3] and
    d_pos [J,3] are scratch."""
    n_j = len(parents)
    d_glob[:], d_pos[:], d_rot[:] = 0.0, 0.0, 0.0
    blend = pose_dirs.shape[0] > 0
    for i in range(len(rest_vertices)):
        gx, gy, gz = grad_v[i, 0], grad_v[i, 1], grad_v[i, 2]
        if gx == 0.0 and gy == 0.0 and gz == 0.0:
            continue
        vx, vy, vz = blended_rest(i, rest_vertices, pose_dirs, rot)
        bx, by, bz = 0.0, 0.0, 0.0  # the gradient of the blended rest vertex: Σ_k w_k G_kᵀ g
        for m in range(weight_joints.shape[1]):
            w = weights[i, m]
            if w == 0.0:
                continue
            k = weight_joints[i, m]
            dx, dy, dz = vx - rest_joints[k, 0], vy - rest_joints[k, 1], vz - rest_joints[k, 2]
            for r, gr in enumerate((gx, gy, gz)):
                d_pos[k, r] += w * gr
                d_glob[k, r, 0] += w * gr * dx
                d_glob[k, r, 1] += w * gr * dy
                d_glob[k, r, 2] += w * gr * dz
            if blend:
                bx += w * (glob[k, 0, 0] * gx + glob[k, 1, 0] * gy + glob[k, 2, 0] * gz)
                by += w * (glob[k, 0, 1] * gx + glob[k, 1, 1] * gy + glob[k, 2, 1] * gz)
                bz += w * (glob[k, 0, 2] * gx + glob[k, 1, 2] * gy + glob[k, 2, 2] * gz)
        if blend:
            for k in range(1, n_j):
                for r in range(3):
                    for s in range(3):
                        row = (k - 1) * 9 + r * 3 + s
                        d_rot[k, r, s] += (bx * pose_dirs[i, 0, row] + by * pose_dirs[i, 1, row]
                                           + bz * pose_dirs[i, 2, row])
    # the chain, children first: G_k = G_p R_k, P_k = G_p (J_k − J_p) + P_p
    for k in range(n_j - 1, 0, -1):
        p = parents[k]
        for a in range(3):
            for c in range(3):
                acc = 0.0
                for r in range(3):
                    acc += glob[p, r, a] * d_glob[k, r, c]
                d_rot[k, a, c] += acc
        for r in range(3):
            for a in range(3):
                acc = d_pos[k, r] * (rest_joints[k, a] - rest_joints[p, a])
                for c in range(3):
                    acc += d_glob[k, r, c] * rot[k, a, c]
                d_glob[p, r, a] += acc
            d_pos[p, r] += d_pos[k, r]
    for r in range(3):
        for c in range(3):
            d_rot[0, r, c] += d_glob[0, r, c]
    g3 = np.empty(3)
    rodrigues_backward(go[0], go[1], go[2], d_rot[0], g3)
    out[:3] = g3
    for k in range(1, n_j):
        rodrigues_backward(hp[k - 1, 0], hp[k - 1, 1], hp[k - 1, 2], d_rot[k], g3)
        out[3 * k:3 * k + 3] = g3
    out[3 * n_j:3 * n_j + 3] = d_pos[0]
