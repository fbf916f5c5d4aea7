"""Linear-blend skinning and its gradient, compiled (numba), for any kinematic tree whose joints come after their
parents (MANO's, SMPL-X's): for searches and steps that work on one pose at a time, or a few.

Scalar loops over joints and vertices: the grasp snap poses and scores tens of thousands of candidate vertices per
round, the polish's gradient steps and the whole-body optimiser's stage 1 back-propagate through the kinematic tree,
where batched torch operations at batch sizes of 1–16 cost more in dispatch than in arithmetic. Everything is float64,
axis-angle rotations; skinning weights as per-vertex lists of (joint, weight) padded with weight 0, pose blend shapes
per vertex ([V, 3, 9(J−1)]; [0, 3, 0] without them). A pose is (root rotation ``go`` [3], the other joints' ``hp``
[J−1, 3], translation ``tr`` [3]).

Numba caches compiled functions per source file: a kernel elsewhere that inlines one of these keeps its cached copy
when only this file changes. After editing it, delete ``service/core/__pycache__/*.nb[ic]`` (a fresh checkout has
no cache).
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np


def check_parents(parents: Sequence[int] | np.ndarray) -> np.ndarray:
    """The parents as int64, checked to come before their children (as the kernels' single pass needs)."""
    parents = np.asarray(parents, dtype=np.int64).copy()
    if any(p >= k for k, p in enumerate(parents) if k):
        raise ValueError("the compiled skinning needs every joint's parent before it in the joint order")
    parents[0] = -1
    return parents


def sparse_weights(lbs_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Skinning weights [V, J] as per-vertex (joint [V, W], weight [V, W]) lists, W the most non-zero weights of a
    vertex, padded with weight 0."""
    w = np.asarray(lbs_weights, dtype=np.float64)
    width = int((w > 0).sum(1).max())
    wj = np.argsort(-w, axis=1, kind="stable")[:, :width]
    return np.ascontiguousarray(wj), np.ascontiguousarray(np.take_along_axis(w, wj, 1))


def blend_rows(pose_dirs: np.ndarray | None) -> np.ndarray:
    """Pose blend shapes in ``smplx``'s layout [9(J−1), 3V] → per vertex [V, 3, 9(J−1)] ([0, 3, 0] for none)."""
    if pose_dirs is None:
        return np.zeros((0, 3, 0))
    pd = np.asarray(pose_dirs, dtype=np.float64)
    return np.ascontiguousarray(pd.reshape(pd.shape[0], -1, 3).transpose(1, 2, 0))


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
    """Rest vertex i plus its pose blend shapes (Σ_j (R_j − I)·P_ij; none when the model has none)."""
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
    """Vertex i of the posed model: LBS, with pose blend shapes where the model has them."""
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
def vertex_backward(rest_vertices: np.ndarray, rest_joints: np.ndarray, weight_joints: np.ndarray, weights: np.ndarray,
                    pose_dirs: np.ndarray, rot: np.ndarray, glob: np.ndarray, grad_v: np.ndarray, d_glob: np.ndarray,
                    d_pos: np.ndarray, d_rot: np.ndarray) -> None:
    """Vertex gradients grad_v [V,3] of one pose → the gradients of its global rotations d_glob [J,3,3], joint
    positions d_pos [J,3] and (through the pose blend shapes) local rotations d_rot [J,3,3], all overwritten."""
    n_j = rot.shape[0]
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


@numba.njit(cache=True)
def chain_backward(go: np.ndarray, hp: np.ndarray, rest_joints: np.ndarray, parents: np.ndarray, rot: np.ndarray,
                   glob: np.ndarray, d_glob: np.ndarray, d_pos: np.ndarray, d_rot: np.ndarray, out: np.ndarray) -> None:
    """The gradients of one pose's global rotations, joint positions and local rotations (as
    :func:`vertex_backward` leaves them; consumed) back through the kinematic tree and Rodrigues to the parameters:
    out [3 + 3(J−1) + 3] = (go, hp flat, tr)."""
    n_j = len(parents)
    # children first: G_k = G_p R_k, P_k = G_p (J_k − J_p) + P_p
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


@numba.njit(cache=True)
def params_backward(go: np.ndarray, hp: np.ndarray, rest_vertices: np.ndarray, rest_joints: np.ndarray,
                    parents: np.ndarray, weight_joints: np.ndarray, weights: np.ndarray, pose_dirs: np.ndarray,
                    rot: np.ndarray, glob: np.ndarray, grad_v: np.ndarray, d_glob: np.ndarray, d_pos: np.ndarray,
                    d_rot: np.ndarray, out: np.ndarray) -> None:
    """Back-propagate vertex gradients grad_v [V,3] of one pose (its joints rot, glob [J,3,3] from
    :func:`pose_joints`) to the parameters: out [3 + 3(J−1) + 3] = (go, hp flat, tr). d_glob, d_rot [J,3,3] and
    d_pos [J,3] are scratch."""
    vertex_backward(rest_vertices, rest_joints, weight_joints, weights, pose_dirs, rot, glob, grad_v, d_glob, d_pos,
                    d_rot)
    chain_backward(go, hp, rest_joints, parents, rot, glob, d_glob, d_pos, d_rot, out)


@numba.njit(cache=True)
def posed_batch(pose: np.ndarray, transl: np.ndarray, rest_vertices: np.ndarray, rest_joints: np.ndarray,
                parents: np.ndarray, weight_joints: np.ndarray, weights: np.ndarray, pose_dirs: np.ndarray,
                rot: np.ndarray, glob: np.ndarray, pos: np.ndarray, out: np.ndarray) -> None:
    """B poses (pose [B,J,3] axis-angle, root first; transl [B,3], added after the skinning as ``smplx`` does) of
    bodies with their own rest geometry (rest_vertices [B,V,3], rest_joints [B,J,3]): vertices into out [B,V,3],
    joint positions into pos [B,J,3]; rot, glob [B,J,3,3] keep the rotations for :func:`batch_backward`."""
    zero = np.zeros(3)
    for b in range(pose.shape[0]):
        posed_vertices(pose[b, 0], pose[b, 1:], zero, rest_vertices[b], rest_joints[b], parents, weight_joints,
                       weights, pose_dirs, rot[b], glob[b], pos[b], out[b])
        for r in range(3):
            out[b, :, r] += transl[b, r]
            pos[b, :, r] += transl[b, r]


@numba.njit(cache=True)
def batch_backward(pose: np.ndarray, rest_vertices: np.ndarray, rest_joints: np.ndarray, parents: np.ndarray,
                   weight_joints: np.ndarray, weights: np.ndarray, pose_dirs: np.ndarray, rot: np.ndarray,
                   glob: np.ndarray, grad_v: np.ndarray, grad_j: np.ndarray, out: np.ndarray) -> None:
    """The gradients of :func:`posed_batch`'s vertices grad_v [B,V,3] and joint positions grad_j [B,J,3] back to its
    parameters: out [B, 3J + 3] = (the pose flat, transl)."""
    n_j = len(parents)
    d_glob, d_pos, d_rot = np.empty((n_j, 3, 3)), np.empty((n_j, 3)), np.empty((n_j, 3, 3))
    for b in range(pose.shape[0]):
        vertex_backward(rest_vertices[b], rest_joints[b], weight_joints, weights, pose_dirs, rot[b], glob[b],
                        grad_v[b], d_glob, d_pos, d_rot)
        d_pos += grad_j[b]
        chain_backward(pose[b, 0], pose[b, 1:], rest_joints[b], parents, rot[b], glob[b], d_glob, d_pos, d_rot,
                       out[b])
        for r in range(3):
            out[b, 3 * n_j + r] = grad_v[b, :, r].sum() + grad_j[b, :, r].sum()
