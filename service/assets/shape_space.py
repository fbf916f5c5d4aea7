"""The stand-in's shape space and joint regressor: PCA of the sampled adults (β ~ N(0, I) spans them) and a
non-negative least-squares regressor from nearby vertices to each joint."""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

from service.assets.annotations import MANO_JOINT_SLOTS
from service.core.bodies.joints import (
    NUM_SMPLX_JOINTS,
    RIGHT_WRIST,
    SMPLX_JOINTS,
    smplx_mirror_permutation,
)

NUM_BETAS = 10


def fit_joint_regressor(verts: np.ndarray, joints: np.ndarray, candidates: list[np.ndarray], mirror: np.ndarray,
                        mean_v: np.ndarray, dirs: np.ndarray, weight_sum: float = 10.0) -> tuple[np.ndarray, float]:
    """J_regressor [55,V] over ``candidates[j]`` with rows summing to one.

    Two steps per joint: non-negative least squares against the joints of all samples (a convex, local start),
    then the smallest correction that makes the regressor exact on the shape space: it regresses the mean joint
    from the mean shape and, for every beta direction, the joints' best linear motion along it (fitted over the
    samples). So J(β) = J_regressor·(v_template + shapedirs·β) follows Anny's rig as well as any linear model can.
    Left rows are the mirror of the right rows and midline rows are made symmetric. Returns the regressor and the
    RMS joint error over the samples (metres)."""
    n_samples, n_vert = verts.shape[:2]
    x = verts.reshape(n_samples, -1) - mean_v.reshape(-1)
    d = dirs.transpose(2, 0, 1).reshape(dirs.shape[2], -1)  # [10, 3V], scaled directions
    coeffs = x @ d.T / np.sum(d * d, axis=1)  # beta of each sample
    design = np.hstack([np.ones((n_samples, 1)), coeffs])
    lin = np.linalg.lstsq(design, joints.reshape(n_samples, -1), rcond=None)[0]  # [11, 55*3]
    j_mean = lin[0].reshape(NUM_SMPLX_JOINTS, 3)
    j_dirs = lin[1:].reshape(-1, NUM_SMPLX_JOINTS, 3)  # [10, 55, 3]
    reg = np.zeros((NUM_SMPLX_JOINTS, n_vert))
    perm = smplx_mirror_permutation()
    for j, name in enumerate(SMPLX_JOINTS):
        if name.startswith("left_"):
            continue
        c = candidates[j]
        a = verts[:, c, :].transpose(0, 2, 1).reshape(3 * n_samples, len(c))  # rows: sample x coordinate
        b = joints[:, j, :].reshape(3 * n_samples)
        w, _ = nnls(np.vstack([a, np.full((1, len(c)), weight_sum)]), np.concatenate([b, [weight_sum]]),
                    maxiter=50 * len(c))
        # exact constraints: sum 1, mean joint, joint motion along each direction (per coordinate)
        rows = [np.ones(len(c))] + [mean_v[c, k] for k in range(3)]
        rhs = [1.0] + [j_mean[j, k] for k in range(3)]
        for q in range(dirs.shape[2]):
            rows += [dirs[c, k, q] for k in range(3)]
            rhs += [j_dirs[q, j, k] for k in range(3)]
        cons, rhs = np.array(rows), np.array(rhs)
        w = w + np.linalg.lstsq(cons, rhs - cons @ w, rcond=None)[0]
        row = np.zeros(n_vert)
        row[c] = w
        mrow = np.zeros(n_vert)
        np.add.at(mrow, mirror, row)
        if perm[j] == j:  # midline: symmetric row
            reg[j] = 0.5 * (row + mrow)
        else:
            reg[j] = row
            reg[perm[j]] = mrow
    pred = (reg @ verts.transpose(1, 0, 2).reshape(n_vert, -1)).reshape(NUM_SMPLX_JOINTS, n_samples, 3)
    pred = pred.transpose(1, 0, 2)
    rms = float(np.sqrt(np.mean(np.sum((pred - joints) ** 2, -1))))
    return reg, rms


def joint_candidates(v: np.ndarray, joints: np.ndarray, comp: np.ndarray, eye_comp: dict[int, int],
                     hand_right: np.ndarray, hand_left: np.ndarray, mirror_ok: np.ndarray) -> list[np.ndarray]:
    """Vertices each joint may be regressed from: its nearest vertices of the right part of the mesh."""
    main = comp == np.bincount(comp).argmax()
    right_hand = np.zeros(len(v), bool)
    right_hand[hand_right] = True
    left_hand = np.zeros(len(v), bool)
    left_hand[hand_left] = True
    out = []
    for j, name in enumerate(SMPLX_JOINTS):
        if name in ("right_eye_smplhf", "left_eye_smplhf"):
            allowed = comp == eye_comp[j]
            k = 64
        elif j in MANO_JOINT_SLOTS:
            allowed = right_hand & mirror_ok
            k = 64 if j != RIGHT_WRIST else 128
        elif name.startswith("left_"):
            out.append(np.zeros(0, np.int64))  # left rows are the mirror of the right rows, not fitted
            continue
        else:
            allowed = main & mirror_ok & ~right_hand & ~left_hand
            k = 192
        ids = np.nonzero(allowed)[0]
        rel = v[ids] - joints[j]
        d = np.linalg.norm(rel, axis=1)
        # the nearest vertices in each octant around the joint, so the joint lies inside their convex hull
        octant = (rel[:, 0] > 0) * 4 + (rel[:, 1] > 0) * 2 + (rel[:, 2] > 0)
        picked = []
        for o in range(8):
            sel = np.nonzero(octant == o)[0]
            picked.extend(sel[np.argsort(d[sel], kind="stable")[:max(1, k // 8)]])
        out.append(np.sort(ids[np.array(picked, dtype=np.int64)]))
    return out


def shape_space(verts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """PCA: mean [V,3], directions [V,3,10] scaled to one standard deviation, std [10], explained fraction [10]."""
    n = len(verts)
    x = verts.reshape(n, -1)
    mean = x.mean(0)
    xc = x - mean
    # the SVD through the small sample Gram matrix (N x N): much faster than an SVD of the N x 3V matrix
    evals, evecs = np.linalg.eigh(xc @ xc.T)
    order = np.argsort(evals)[::-1]
    s = np.sqrt(np.clip(evals[order], 0.0, None))
    vt = (evecs[:, order[:NUM_BETAS]].T @ xc) / s[:NUM_BETAS, None]
    std = s[:NUM_BETAS] / np.sqrt(n - 1)
    dirs = vt[:NUM_BETAS] * std[:, None]
    # deterministic signs: +beta1 makes the body taller, the others have their largest entry positive
    for k in range(NUM_BETAS):
        d = dirs[k].reshape(-1, 3)
        if k == 0:
            top, bottom = np.argmax(mean.reshape(-1, 3)[:, 1]), np.argmin(mean.reshape(-1, 3)[:, 1])
            sign = np.sign(d[top, 1] - d[bottom, 1]) or 1.0
        else:
            sign = np.sign(dirs[k][np.argmax(np.abs(dirs[k]))]) or 1.0
        dirs[k] *= sign
    explained = s[:NUM_BETAS] ** 2 / np.sum(s ** 2)
    return mean.reshape(-1, 3), dirs.reshape(NUM_BETAS, -1, 3).transpose(1, 2, 0), std, explained
