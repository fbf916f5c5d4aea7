"""Stage 1 of the whole-body optimisation, compiled: the same objective as :mod:`~service.core.wholebody.objective`
and :mod:`~service.core.wholebody.balance` (with the subset skinning), its gradient written out, and Adam, all in
float64 numba loops.

At batch sizes of 1–8 the torch version of an iteration costs a few milliseconds in operator dispatch (about two
thousand operator calls for a body of ~1,500 vertices); here an iteration is a few compiled calls: the skinning
(:func:`~service.core.bodies.skinning_kernels.posed_batch`), :func:`objective` (every term's value and its
gradient with respect to the posed vertices, the joints and the body pose) and the skinning's gradient
(:func:`~service.core.bodies.skinning_kernels.batch_backward`). The torch objective stays the reference: the tests
check values and gradients against it, and the ``paper`` profile runs it.

Each term's gradient, per sample (weights and thresholds as in the torch modules):

* penetration: with σ = s·d², ∂/∂d of relu(t − σ) is −2|d| where σ < t (plus 2|d| on the vertices the bad ones cut
  off from the largest outside component); ∂d/∂x is the grid's trilinear gradient;
* hand, pose prior: the squared errors' 2·error / count;
* gaze and lean: arccos of a clamped cosine (zero where clamped); posture: −h₀·h/|h|;
* balance: the margin is the least signed distance to the base of support's hull edges (the hull of the support
  vertices within 2 cm of the floor, found each iteration by a monotone chain), its gradient that edge's with
  respect to the centre of mass and the edge's two ends (or, with fewer than three such points, the nearest one's);
* legs and head: the lowest vertex of each leg, the outermost plane at each head vertex;
* floored: every vertex and joint moves down by the lowest floor vertex's height, whose gradient goes to that vertex.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
import torch

from service.core.bodies.layout import full_pose
from service.core.bodies.skinning_kernels import batch_backward, posed_batch
from service.core.bodies.subset import SubsetSmplx
from service.core.geometry.distance_field import ReceptacleDistanceField, trilinear_gradient
from service.core.wholebody.balance import (
    BALANCE_MARGIN_M,
    HEAD_CLEARANCE_M,
    LEG_ON_FLOOR_M,
    SUPPORT_NEAR_M,
    StandingTerms,
)
from service.core.wholebody.objective import HAND_FACTOR_STAGE1, PEN_THRESHOLD

TERMS = ("penetration", "floor", "pose_prior", "hand", "gaze", "posture", "balance", "legs", "lean", "head")

ADAM_BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults
ADAM_EPS = 1e-8


@dataclass(frozen=True)
class Stage1Problem:
    """What :func:`objective` reads besides the posed bodies, as flat arrays (positions index the subset model's
    vertices; ``floor`` and ``support`` are the same group, the soles then the simplified vertices)."""

    simplified: np.ndarray  # [P] positions
    hand: np.ndarray  # [H]
    gaze: np.ndarray  # [2] back of the head, between the eyes
    floor: np.ndarray  # [F]
    edge_ptr: np.ndarray  # [P + 1] the simplified vertices' graph, CSR over positions in ``simplified``
    edge_to: np.ndarray  # [2E]
    emphasis: np.ndarray  # [K] positions in ``hand``
    guide: np.ndarray  # [N, H, 3]
    target: np.ndarray  # [N, 3]
    prior: np.ndarray  # [N, 63]
    h0: np.ndarray  # [N, 3] the initial posture vector
    mass: np.ndarray  # [P] (empty without the standing terms)
    legs: np.ndarray  # [F] leg of each floor vertex: 0 left, 1 right, −1 neither
    head: np.ndarray  # [Q] positions in ``simplified``
    planes: np.ndarray  # [G, 4] the receptacle's convex hull (empty: no head term)
    lean_free: np.ndarray  # [N] rad
    volume: np.ndarray  # [Z, Y, X] float32 receptacle distance grid (empty: no receptacle)
    grid_lo: np.ndarray  # [3]
    grid_inv_res: float
    weights: np.ndarray  # [len(TERMS)], 0 for a term left out
    floored: bool
    standing: bool

    def arrays(self) -> tuple:
        """The fields in :func:`objective`'s argument order."""
        return (self.simplified, self.hand, self.gaze, self.floor, self.edge_ptr, self.edge_to, self.emphasis,
                self.guide, self.target, self.prior, self.h0, self.mass, self.legs, self.head, self.planes,
                self.lean_free, self.volume, self.grid_lo, self.grid_inv_res, self.weights, self.floored,
                self.standing)


def stage1_problem(pos: dict[str, torch.Tensor], edges: tuple[np.ndarray, np.ndarray], emphasis: np.ndarray,
                   guide: torch.Tensor, target: torch.Tensor, prior: torch.Tensor, h0: torch.Tensor,
                   weights: dict[str, float], field: ReceptacleDistanceField | None, standing: StandingTerms | None,
                   support_leg: np.ndarray | None, floored: bool) -> Stage1Problem:
    """The :class:`Stage1Problem` of a batch: ``pos`` the :class:`~service.core.wholebody.poser.Poser`'s vertex
    positions, the rest as :func:`~service.core.wholebody.optimise.optimise` builds them for the torch loop."""
    p = len(pos["simplified"])
    src, dst = (np.asarray(e, dtype=np.int64) for e in edges)
    order = np.argsort(src, kind="stable")
    ptr = np.zeros(p + 1, dtype=np.int64)
    np.add.at(ptr, src + 1, 1)

    def f64(x: torch.Tensor | np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.asarray(x.detach() if isinstance(x, torch.Tensor) else x, dtype=np.float64))

    n = len(guide)
    empty = np.zeros(0, dtype=np.int64)
    if standing is not None:
        mass, head = f64(standing.mass), standing.head.numpy().astype(np.int64)
        planes = f64(standing.planes) if standing.planes is not None else np.zeros((0, 4))
        lean_free, legs = f64(standing.lean_free).reshape(n), np.asarray(support_leg, dtype=np.int64)
    else:
        mass, head, planes, lean_free = np.zeros(0), empty, np.zeros((0, 4)), np.zeros(n)
        legs = np.full(len(pos["floor"]), -1, dtype=np.int64)
    if field is not None:
        volume, lo, inv_res = field.values_zyx, np.asarray(field.lo, dtype=np.float64), 1.0 / field.resolution
    else:
        volume, lo, inv_res = np.zeros((0, 0, 0), np.float32), np.zeros(3), 1.0
    return Stage1Problem(
        simplified=pos["simplified"].numpy().astype(np.int64), hand=pos["hand"].numpy().astype(np.int64),
        gaze=pos["gaze"].numpy().astype(np.int64), floor=pos["floor"].numpy().astype(np.int64),
        edge_ptr=np.cumsum(ptr), edge_to=np.ascontiguousarray(dst[order]),
        emphasis=np.asarray(emphasis, dtype=np.int64), guide=f64(guide), target=f64(target), prior=f64(prior),
        h0=f64(h0), mass=mass, legs=legs, head=head, planes=planes, lean_free=lean_free,
        volume=np.ascontiguousarray(volume, dtype=np.float32), grid_lo=lo, grid_inv_res=float(inv_res),
        weights=np.array([float(weights.get(k, 0.0)) for k in TERMS]), floored=bool(floored),
        standing=standing is not None)


@numba.njit(cache=True)
def _cross(ox: float, oy: float, ax: float, ay: float, bx: float, by: float) -> float:
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@numba.njit(cache=True)
def convex_hull(xy: np.ndarray) -> np.ndarray:
    """Indices of the 2-D convex hull's vertices of points xy [M, 2], counter-clockwise, collinear points left out
    (Andrew's monotone chain); fewer than three when the points are collinear."""
    m = xy.shape[0]
    order = np.arange(m)
    for i in range(1, m):  # insertion sort by (x, y): a few dozen points
        j = i
        while j > 0 and (xy[order[j - 1], 0] > xy[order[j], 0]
                         or (xy[order[j - 1], 0] == xy[order[j], 0] and xy[order[j - 1], 1] > xy[order[j], 1])):
            order[j - 1], order[j] = order[j], order[j - 1]
            j -= 1
    hull = np.empty(2 * m + 1, dtype=np.int64)
    k = 0
    for i in range(m):
        q = order[i]
        while k >= 2 and _cross(xy[hull[k - 2], 0], xy[hull[k - 2], 1], xy[hull[k - 1], 0], xy[hull[k - 1], 1],
                                xy[q, 0], xy[q, 1]) <= 0.0:
            k -= 1
        hull[k] = q
        k += 1
    lower = k + 1
    for i in range(m - 2, -1, -1):
        q = order[i]
        while k >= lower and _cross(xy[hull[k - 2], 0], xy[hull[k - 2], 1], xy[hull[k - 1], 0],
                                    xy[hull[k - 1], 1], xy[q, 0], xy[q, 1]) <= 0.0:
            k -= 1
        hull[k] = q
        k += 1
    return hull[:max(k - 1, 1)] if m > 1 else hull[:m]


@numba.njit(cache=True)
def cut_off(bad: np.ndarray, edge_ptr: np.ndarray, edge_to: np.ndarray, out: np.ndarray) -> int:
    """The outside (not ``bad``) vertices that are not in the largest outside component once the bad vertices and
    their edges are removed (ties: the component with the lowest vertex) into out → their count (as
    :func:`~service.core.wholebody.objective._cut_off`)."""
    p = len(bad)
    label = np.full(p, -1, dtype=np.int64)
    size = np.zeros(p, dtype=np.int64)
    stack = np.empty(p, dtype=np.int64)
    n_comp = 0
    for s in range(p):
        if bad[s] or label[s] >= 0:
            continue
        label[s] = n_comp
        stack[0] = s
        top = 1
        while top:
            top -= 1
            v = stack[top]
            size[n_comp] += 1
            for e in range(edge_ptr[v], edge_ptr[v + 1]):
                u = edge_to[e]
                if not bad[u] and label[u] < 0:
                    label[u] = n_comp
                    stack[top] = u
                    top += 1
        n_comp += 1
    if n_comp <= 1:
        return 0
    best = 0
    for c in range(1, n_comp):
        if size[c] > size[best]:
            best = c
    count = 0
    for v in range(p):
        if not bad[v] and label[v] != best:
            out[count] = v
            count += 1
    return count


@numba.njit(cache=True)
def _arccos_grad(c: float) -> tuple[float, float]:
    """arccos of c clamped to ±(1 − 1e-6), and its derivative in c (zero where clamped)."""
    lo, hi = -1.0 + 1e-6, 1.0 - 1e-6
    if c <= lo:
        return np.arccos(lo), 0.0
    if c >= hi:
        return np.arccos(hi), 0.0
    return np.arccos(c), -1.0 / np.sqrt(1.0 - c * c)


@numba.njit(cache=True)
def objective(verts: np.ndarray, joints: np.ndarray, body_pose: np.ndarray, simplified: np.ndarray,
              hand: np.ndarray, gaze: np.ndarray, floor: np.ndarray, edge_ptr: np.ndarray, edge_to: np.ndarray,
              emphasis: np.ndarray, guide: np.ndarray, target: np.ndarray, prior: np.ndarray, h0: np.ndarray,
              mass: np.ndarray, legs: np.ndarray, head: np.ndarray, planes: np.ndarray, lean_free: np.ndarray,
              volume: np.ndarray, grid_lo: np.ndarray, grid_inv_res: float, weights: np.ndarray, floored: bool,
              standing: bool, terms: np.ndarray, grad_v: np.ndarray, grad_j: np.ndarray,
              grad_pose: np.ndarray) -> None:
    """Stage 1's terms of each posed body (verts [N,V,3], joints [N,J,3], body_pose [N,63]) into terms
    [N, len(TERMS)], and the gradient of Σ weights·terms with respect to the vertices, the joints and the body
    pose into grad_v, grad_j and grad_pose (overwritten)."""
    n = verts.shape[0]
    p, nh, nf = len(simplified), len(hand), len(floor)
    w_pen, w_floor, w_prior, w_hand, w_gaze, w_post, w_bal, w_legs, w_lean, w_head = (
        weights[0], weights[1], weights[2], weights[3], weights[4], weights[5], weights[6], weights[7], weights[8],
        weights[9])
    grad_v[:] = 0.0
    grad_j[:] = 0.0
    terms[:] = 0.0
    bad = np.empty(p, dtype=np.bool_)
    sd = np.empty(p)
    gsd = np.empty((p, 3))
    cut = np.empty(p, dtype=np.int64)
    sel = np.empty(nf, dtype=np.int64)
    for b in range(n):
        v, j, gv, gj = verts[b], joints[b], grad_v[b], grad_j[b]
        # the lowest floor vertex: floored, every vertex and joint moves down by its height
        low, arg = np.inf, 0
        for i in range(nf):
            z = v[floor[i], 2]
            if z < low:
                low, arg = z, i
        lift = low if floored else 0.0
        sum_gz = 0.0  # Σ ∂L/∂z of everything moved by the lift
        if not floored:
            terms[b, 1] = abs(low)
            if low != 0.0:
                gv[floor[arg], 2] += w_floor * np.sign(low)

        # penetration of the simplified vertices into the receptacle
        if volume.size:
            pen = 0.0
            any_bad = False
            all_bad = True
            for i in range(p):
                x = v[simplified[i]]
                val, dx, dy, dz = trilinear_gradient(x[0], x[1], x[2] - lift, volume, grid_lo, grid_inv_res)
                sd[i] = val
                gsd[i, 0], gsd[i, 1], gsd[i, 2] = dx, dy, dz
                sigma = abs(val) * val
                bad[i] = sigma < PEN_THRESHOLD
                any_bad |= bad[i]
                all_bad &= bad[i]
                if bad[i]:
                    pen += PEN_THRESHOLD - sigma
                    g = -w_pen * 2.0 * abs(val) / p
                    for a in range(3):
                        gv[simplified[i], a] += g * gsd[i, a]
                    sum_gz += g * gsd[i, 2]
            pen /= p
            if any_bad and not all_bad:
                for c in range(cut_off(bad, edge_ptr, edge_to, cut)):
                    i = cut[c]
                    pen += abs(sd[i]) * sd[i] / p
                    g = w_pen * 2.0 * abs(sd[i]) / p
                    for a in range(3):
                        gv[simplified[i], a] += g * gsd[i, a]
                    sum_gz += g * gsd[i, 2]
            terms[b, 0] = pen

        # pose prior
        acc = 0.0
        for k in range(63):
            d = body_pose[b, k] - prior[b, k]
            acc += d * d
            grad_pose[b, k] = w_prior * 2.0 * d / 63.0
        terms[b, 2] = acc / 63.0

        # hand onto its guide
        acc, acc_e = 0.0, 0.0
        for i in range(nh):
            for a in range(3):
                d = v[hand[i], a] - (lift if a == 2 else 0.0) - guide[b, i, a]
                acc += d * d
                gv[hand[i], a] += w_hand * 2.0 * d / (3.0 * nh)
                if a == 2:
                    sum_gz += w_hand * 2.0 * d / (3.0 * nh)
        ne = len(emphasis)
        for e in range(ne):
            i = emphasis[e]
            for a in range(3):
                d = v[hand[i], a] - (lift if a == 2 else 0.0) - guide[b, i, a]
                acc_e += d * d
                g = w_hand * HAND_FACTOR_STAGE1 * 2.0 * d / (3.0 * ne)
                gv[hand[i], a] += g
                if a == 2:
                    sum_gz += g
        terms[b, 3] = acc / (3.0 * nh) + HAND_FACTOR_STAGE1 * acc_e / (3.0 * ne)

        # gaze: the head's forward vector towards the object (the lift cancels in u; w's z moves)
        vb, vf = v[gaze[0]], v[gaze[1]]
        u = vf - vb
        w = np.empty(3)
        w[0], w[1], w[2] = target[b, 0] - vb[0], target[b, 1] - vb[1], target[b, 2] - (vb[2] - lift)
        nu, nw = np.sqrt((u * u).sum()), np.sqrt((w * w).sum())
        du, dw = nu + 1e-4, nw + 1e-4
        uw = (u * w).sum()
        ang, dang = _arccos_grad(uw / du / dw)
        terms[b, 4] = ang
        if dang != 0.0:
            g = w_gaze * dang
            for a in range(3):
                gu = g * (w[a] / (du * dw) - uw / (du * du * dw) * u[a] / max(nu, 1e-30))
                gw = g * (u[a] / (du * dw) - uw / (du * dw * dw) * w[a] / max(nw, 1e-30))
                gv[gaze[1], a] += gu
                gv[gaze[0], a] += -gu - gw
                if a == 2:
                    sum_gz -= gw  # both vertices moved down: the z gradients −gu − gw and gu sum to −gw
        # posture (translation-free: the lift cancels)
        hx = j[0, 0] - 0.5 * (j[7, 0] + j[8, 0])
        hy = j[0, 1] - 0.5 * (j[7, 1] + j[8, 1])
        hz = j[0, 2] - 0.5 * (j[7, 2] + j[8, 2])
        nh_ = np.sqrt(hx * hx + hy * hy + hz * hz)
        den = nh_ + 1e-8
        dot = h0[b, 0] * hx + h0[b, 1] * hy + h0[b, 2] * hz
        terms[b, 5] = -dot / den
        hv = (hx, hy, hz)
        for a in range(3):
            g = -w_post * (h0[b, a] / den - dot * hv[a] / (max(nh_, 1e-30) * den * den))
            gj[0, a] += g
            gj[7, a] -= 0.5 * g
            gj[8, a] -= 0.5 * g

        if standing:
            # centre of mass and its margin inside the base of support
            qx, qy = 0.0, 0.0
            for i in range(p):
                qx += mass[i] * v[simplified[i], 0]
                qy += mass[i] * v[simplified[i], 1]
            m_sel = 0
            for i in range(nf):
                if abs(v[floor[i], 2] - lift) <= SUPPORT_NEAR_M:
                    sel[m_sel] = i
                    m_sel += 1
            if m_sel == 0:
                sel[0] = arg
                m_sel = 1
            xy = np.empty((m_sel, 2))
            for k in range(m_sel):
                xy[k, 0], xy[k, 1] = v[floor[sel[k]], 0], v[floor[sel[k]], 1]
            hull = convex_hull(xy) if m_sel >= 3 else np.zeros(0, dtype=np.int64)
            gq = np.zeros(2)
            if len(hull) >= 3:
                margin, best = np.inf, 0
                for k in range(len(hull)):
                    a0, a1 = xy[hull[k]], xy[hull[(k + 1) % len(hull)]]
                    ex, ey = a1[0] - a0[0], a1[1] - a0[1]
                    c = (ex * (qy - a0[1]) - ey * (qx - a0[0])) / max(np.sqrt(ex * ex + ey * ey), 1e-9)
                    if c < margin:
                        margin, best = c, k
                gm = -w_bal * 2.0 * max(BALANCE_MARGIN_M - margin, 0.0)
                if gm != 0.0:
                    i0, i1 = hull[best], hull[(best + 1) % len(hull)]
                    a0, a1 = xy[i0], xy[i1]
                    ex, ey = a1[0] - a0[0], a1[1] - a0[1]
                    wx, wy = qx - a0[0], qy - a0[1]
                    ne_ = max(np.sqrt(ex * ex + ey * ey), 1e-9)
                    cr = ex * wy - ey * wx
                    dex, dey = wy / ne_ - cr * ex / ne_ ** 3, -wx / ne_ - cr * ey / ne_ ** 3  # ∂m/∂e
                    dwx, dwy = -ey / ne_, ex / ne_  # ∂m/∂w = ∂m/∂q
                    gq[0], gq[1] = gm * dwx, gm * dwy
                    gv[floor[sel[i1]], 0] += gm * dex
                    gv[floor[sel[i1]], 1] += gm * dey
                    gv[floor[sel[i0]], 0] += gm * (-dex - dwx)
                    gv[floor[sel[i0]], 1] += gm * (-dey - dwy)
            else:
                margin, best = np.inf, 0
                for k in range(m_sel):
                    d = np.sqrt((xy[k, 0] - qx) ** 2 + (xy[k, 1] - qy) ** 2)
                    if d < margin:
                        margin, best = d, k
                margin = -margin
                gm = -w_bal * 2.0 * max(BALANCE_MARGIN_M - margin, 0.0)
                if gm != 0.0 and -margin > 0.0:
                    ux_, uy_ = (xy[best, 0] - qx) / -margin, (xy[best, 1] - qy) / -margin  # ∂(−|p − q|)/∂q
                    gq[0], gq[1] = gm * ux_, gm * uy_
                    gv[floor[sel[best]], 0] -= gm * ux_
                    gv[floor[sel[best]], 1] -= gm * uy_
            terms[b, 6] = max(BALANCE_MARGIN_M - margin, 0.0) ** 2
            if gq[0] != 0.0 or gq[1] != 0.0:
                for i in range(p):
                    gv[simplified[i], 0] += mass[i] * gq[0]
                    gv[simplified[i], 1] += mass[i] * gq[1]
            # each leg's lowest vertex on the floor
            legs_term = 0.0
            for leg in range(2):
                lz, li = np.inf, -1
                for i in range(nf):
                    if legs[i] == leg and v[floor[i], 2] - lift < lz:
                        lz, li = v[floor[i], 2] - lift, i
                if li < 0:
                    continue
                r = max(abs(lz) - LEG_ON_FLOOR_M, 0.0)
                legs_term += r * r
                if r > 0.0:
                    g = w_legs * 2.0 * r * np.sign(lz)
                    gv[floor[li], 2] += g
                    sum_gz += g
            terms[b, 7] = legs_term
            # trunk lean past its free angle
            dx, dy, dz = j[12, 0] - j[0, 0], j[12, 1] - j[0, 1], j[12, 2] - j[0, 2]
            nd = np.sqrt(dx * dx + dy * dy + dz * dz)
            ndc = max(nd, 1e-9)
            ang, dang = _arccos_grad(dz / ndc)
            r = max(ang - lean_free[b], 0.0)
            terms[b, 8] = r * r
            if r > 0.0 and dang != 0.0:
                g = w_lean * 2.0 * r * dang
                dd = (-dz * dx / ndc ** 3, -dz * dy / ndc ** 3, 1.0 / ndc - dz * dz / ndc ** 3)
                for a in range(3):
                    gj[12, a] += g * dd[a]
                    gj[0, a] -= g * dd[a]
            # the head out of the receptacle's hull
            nq = len(head)
            if planes.shape[0] and nq:
                acc = 0.0
                for h in range(nq):
                    x = v[simplified[head[h]]]
                    best_o, bf = -np.inf, 0
                    for f in range(planes.shape[0]):
                        o = (planes[f, 0] * x[0] + planes[f, 1] * x[1] + planes[f, 2] * (x[2] - lift)
                             + planes[f, 3])
                        if o > best_o:
                            best_o, bf = o, f
                    r = max(HEAD_CLEARANCE_M - best_o, 0.0)
                    acc += r * r
                    if r > 0.0:
                        g = -w_head * 2.0 * r / nq
                        for a in range(3):
                            gv[simplified[head[h]], a] += g * planes[bf, a]
                        sum_gz += g * planes[bf, 2]
                terms[b, 9] = acc / nq
        if floored:
            # every vertex and joint read above moved by −lift: ∂L/∂lift = −Σ ∂L/∂z, onto the lowest floor vertex
            sum_gz_j = 0.0
            for k in range(j.shape[0]):
                sum_gz_j += gj[k, 2]
            gv[floor[arg], 2] -= sum_gz + sum_gz_j


Progress = Callable[[str, int, int], None]


def terms_and_gradient(model: SubsetSmplx, problem: Stage1Problem, pose: np.ndarray, transl: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Stage 1's terms [N, len(TERMS)] of the bodies at full poses [N, J, 3] (axis-angle) and translations [N, 3],
    and the gradient [N, 69] of each body's Σ weights·terms with respect to its free parameters (global orientation,
    body pose, translation)."""
    arrays = model.kernel_arrays()
    n, nj, nv = pose.shape[0], pose.shape[1], arrays[0].shape[1]
    rot, glob = np.empty((n, nj, 3, 3)), np.empty((n, nj, 3, 3))
    jpos, verts = np.empty((n, nj, 3)), np.empty((n, nv, 3))
    terms = np.empty((n, len(TERMS)))
    g_v, g_j, g_bp = np.empty((n, nv, 3)), np.empty((n, nj, 3)), np.empty((n, 63))
    g_out = np.empty((n, 3 * nj + 3))
    posed_batch(pose, transl, *arrays, rot, glob, jpos, verts)
    objective(verts, jpos, np.ascontiguousarray(pose[:, 1:22].reshape(n, 63)), *problem.arrays(), terms, g_v, g_j,
              g_bp)
    batch_backward(pose, *arrays, rot, glob, g_v, g_j, g_out)
    grad = np.concatenate([g_out[:, :66], g_out[:, 3 * nj:]], 1)
    grad[:, 3:66] += g_bp
    return terms, grad


def run_stage1(model: SubsetSmplx, problem: Stage1Problem, params: dict[str, torch.Tensor], lr: float,
               iterations: int, stop: Callable[[int, torch.Tensor], bool],
               report: Progress) -> tuple[dict[str, torch.Tensor], int]:
    """Adam (as ``torch.optim.Adam``) on the body pose, global orientation and translation of the batch against
    :func:`objective` → (params with those three replaced, iterations run)."""
    n = model.batch
    dtype = model.shaped.dtype
    with torch.no_grad():
        pose = np.ascontiguousarray(full_pose(params, n, dtype).double().numpy())
    transl = np.ascontiguousarray(params["transl"].detach().double().numpy().reshape(n, 3))
    x = np.concatenate([pose[:, :22].reshape(n, 66), transl], 1)  # global orient, body pose, transl
    m1, m2 = np.zeros_like(x), np.zeros_like(x)
    b1, b2 = ADAM_BETAS
    it = -1
    for it in range(iterations):
        terms, grad = terms_and_gradient(model, problem, pose, transl)
        step = it + 1
        m1 = b1 * m1 + (1.0 - b1) * grad
        m2 = b2 * m2 + (1.0 - b2) * grad * grad
        denom = np.sqrt(m2) / np.sqrt(1.0 - b2 ** step) + ADAM_EPS
        x = x - (lr / (1.0 - b1 ** step)) * m1 / denom
        pose[:, :22] = x[:, :66].reshape(n, 22, 3)
        transl[:] = x[:, 66:]
        report("optimisation:stage1", step, iterations)
        if stop(it, torch.from_numpy(terms @ problem.weights)):
            break
    out = dict(params)
    out["global_orient"] = torch.as_tensor(x[:, :3], dtype=dtype)
    out["body_pose"] = torch.as_tensor(x[:, 3:66], dtype=dtype)
    out["transl"] = torch.as_tensor(x[:, 66:], dtype=dtype)
    return out, it + 1
