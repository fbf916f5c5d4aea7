"""The grasp synthesiser: placement, closing, refinement, relaxation and acceptance of right-hand grasps on one object
at a time, batched in torch on the CPU."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import torch
import trimesh

from service.core.geometry.sdf import MeshSDF
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle, shortest_arc
from service.core.vectors import unit
from service.training.synth.grasps.config import CONTACT_M, GraspSynthConfig
from service.training.synth.grasps.fingers import (
    FINGER_JOINTS,
    FINGERS,
    LONG_FINGERS,
    N_PARAMS,
    PARAM_HI,
    PARAM_LO,
    link_parameters,
)
from service.training.synth.grasps.force_closure import force_closure
from service.training.synth.grasps.frames import transform_mano
from service.training.synth.grasps.hand_kit import HandKit
from service.training.synth.grasps.object_fields import MeshNormals, SDFGrid, SurfaceSamples
from service.training.synth.grasps.records import GraspRecord, ObjectResult
from service.training.synth.grasps.shapes import APERTURE, SHAPES

EXACT_BEYOND_M = 0.004  # grid distance past which a point of a finished hand is not re-checked exactly


class GraspSynthesizer:
    """Synthesises and checks grasps for one object at a time (the recipe: :mod:`service.training.synth.grasps`)."""

    def __init__(self, kit: HandKit | None = None, config: GraspSynthConfig | None = None) -> None:
        self.kit = kit or HandKit()
        self.cfg = config or GraspSynthConfig()
        k = self.kit
        self._regions = [torch.as_tensor(r) for r in k.finger_regions]
        self._palm = torch.as_tensor(k.palm_region)
        self._inner = torch.as_tensor(np.nonzero(k.inner)[0])

    # -- placement ------------------------------------------------------------------------------------------------

    def _targets(self, mesh: trimesh.Trimesh, surface: SurfaceSamples, n: int, rng: np.random.Generator):
        """Approach directions u [n,3] and target points [n,3]: a random surface sample, u its normal tilted by
        about 20° at random; the target is where a ray along −u from outside first meets the object (so a
        hidden point, inside a bowl say, gives way to the surface in front of it)."""
        i = rng.integers(len(surface.points), size=n)
        u = unit(surface.normals[i] + 0.35 * rng.normal(size=(n, 3)))
        radius = float(np.linalg.norm(mesh.extents)) + 0.05
        origin = surface.points[i] + radius * u
        locs, ray_ids, _ = mesh.ray.intersects_location(origin, -u, multiple_hits=False)
        hit = np.full((n, 3), np.nan)
        hit[ray_ids] = locs
        ok = np.nonzero(~np.isnan(hit[:, 0]))[0]
        return u[ok], hit[ok]

    def _choose_roll(self, mesh: trimesh.Trimesh, target: np.ndarray, u: np.ndarray, w: np.ndarray,
                     shape_ids: np.ndarray, rng: np.random.Generator, n_rolls: int = 12) -> np.ndarray:
        """Per candidate, a roll angle about u such that the object fits between the thumb and the fingers.

        The part to hold is centred at c, up to 2 cm below the target point along −u (half the object's thickness
        there when thinner); for each roll, rays along ±w (the rolled opposition axis) from outside towards c
        measure the object's span on that line, which must fit the shape's aperture. Random among the rolls that
        fit; the narrowest otherwise."""
        n = len(u)
        radius = float(np.linalg.norm(mesh.extents)) + 0.05
        start = target - 1e-4 * u
        locs, rid, _ = mesh.ray.intersects_location(start, -u, multiple_hits=False)
        thick = np.full(n, 0.04)
        thick[rid] = np.linalg.norm(locs - start[rid], axis=1)
        self._depth_c = np.minimum(0.02, thick / 2)
        c = target - self._depth_c[:, None] * u
        angles = np.arange(n_rolls) * 2 * np.pi / n_rolls
        turns = axis_angle_to_matrix(np.repeat(u, n_rolls, 0) * np.tile(angles, n)[:, None])
        axes = np.einsum("nrij,nj->nri", turns.reshape(n, n_rolls, 3, 3), w)  # [n,R,3]
        cc = np.repeat(c[:, None], n_rolls, 1)
        spans = []
        for sign in (1.0, -1.0):
            o = (cc + sign * radius * axes).reshape(-1, 3)
            d = (-sign * axes).reshape(-1, 3)
            lo, ri, _ = mesh.ray.intersects_location(o, d, multiple_hits=False)
            dist = np.full(len(o), 0.0)
            dist[ri] = radius - np.linalg.norm(lo - o[ri], axis=1)  # distance from c to the hit, outwards
            spans.append(dist.reshape(n, n_rolls))
        width = spans[0] + spans[1]
        out = np.empty(n)
        for i in range(n):
            aperture = APERTURE[SHAPES[shape_ids[i]].name]
            ok = np.nonzero((width[i] <= aperture) & (width[i] >= 0.005))[0]
            pick = rng.choice(ok) if len(ok) else int(np.argmin(width[i]))
            out[i] = angles[pick] + rng.uniform(-0.5, 0.5) * 2 * np.pi / n_rolls
        self._fits = (width.min(1) <= np.array([APERTURE[SHAPES[s].name] for s in shape_ids]))
        return out

    def _initial(self, mesh, grid: SDFGrid, n: int, rng: np.random.Generator):
        k = self.kit
        n_want = n
        u, target = self._targets(mesh, grid.surface, 3 * n, rng)
        n = len(u)
        shape_ids = rng.choice(len(SHAPES), size=n, p=np.asarray(self.cfg.shape_weights) / sum(self.cfg.shape_weights))
        jitter = rng.normal(scale=0.08, size=(n, N_PARAMS))
        open_p = np.stack([SHAPES[s].open for s in shape_ids]) + jitter
        closed_p = np.stack([SHAPES[s].closed for s in shape_ids]) + jitter
        open_p, closed_p = np.clip(open_p, PARAM_LO, PARAM_HI), np.clip(closed_p, PARAM_LO, PARAM_HI)
        params = torch.as_tensor(open_p, dtype=torch.float32)
        with torch.no_grad():
            v0, _ = k.forward(torch.zeros(n, 3), torch.zeros(n, 3), params)
        v0 = v0.double().numpy()
        d0 = k.palm_direction(v0)  # [n,3] in the hand frame
        # aim point in the hand frame: palm centre (power, lateral) or between thumb and index tips (pinch, tripod)
        b = k.palm_pair[1]
        palm_pt = v0[:, b] + 0.01 * d0
        pinch_pt = 0.5 * (v0[:, k.fingertips["thumb"]] + v0[:, k.fingertips["index"]])
        is_pinch = np.array([SHAPES[s].centre == "pinch" for s in shape_ids])
        aim = np.where(is_pinch[:, None], pinch_pt, palm_pt)
        # rotation: palm direction → −u, then a roll about u that puts the object's narrow side between the thumb
        # and the fingers (random among the rolls that fit the shape's aperture)
        r_align = shortest_arc(d0, -u)
        # opposition axis: thumb tip → index tip (pinch, tripod); the fingers' direction (power, lateral: the object
        # lies across the palm and the fingers wrap around it)
        along = np.broadcast_to(k.rest_joints[4] - k.rest_joints[0], v0[:, 0].shape)
        w = np.where(is_pinch[:, None], v0[:, k.fingertips["index"]] - v0[:, k.fingertips["thumb"]], along)
        w = unit(w - (w * d0).sum(1, keepdims=True) * d0)  # opposition axis in the hand frame, ⊥ palm direction
        w_world = np.einsum("nij,nj->ni", r_align, w)
        roll_angle = self._choose_roll(mesh, target, u, w_world, shape_ids, rng)
        roll = axis_angle_to_matrix(u * roll_angle[:, None])
        rot = roll @ r_align
        keep = np.nonzero(self._fits)[0][:n_want]  # candidates whose target part fits the hand
        n = len(keep)
        u, target, shape_ids, open_p, closed_p = u[keep], target[keep], shape_ids[keep], open_p[keep], closed_p[keep]
        v0, d0, aim, rot = v0[keep], d0[keep], aim[keep], rot[keep]
        depth_c, is_pinch = self._depth_c[keep], is_pinch[keep]
        # slide along u: the aim point at target + s·u; find the first s (from far) that touches, back off 2 mm
        s_grid = np.linspace(0.12, -0.06, 46)
        hand_local = torch.as_tensor(v0 - aim[:, None], dtype=torch.float32)  # [n,V,3]
        rot_t = torch.as_tensor(rot, dtype=torch.float32)
        rotated = hand_local @ rot_t.transpose(1, 2)
        base = torch.as_tensor(target, dtype=torch.float32)
        ut = torch.as_tensor(u, dtype=torch.float32)
        # what stops the approach: the palm, the proximal phalanges and the fingers that take no part (the thumb
        # and the active fingers' tips close afterwards); pinch shapes stop at the latest with the tips' midpoint
        # at the centre of the part to hold
        block = np.isin(k.link, (0, 1, 4, 7, 10))[None].repeat(n, 0)
        for i, sid in enumerate(shape_ids):
            for f in LONG_FINGERS:
                if f not in SHAPES[sid].active:
                    block[i] |= np.isin(k.link, FINGER_JOINTS[f])
        block_t = torch.as_tensor(block)
        with torch.no_grad():
            mins = torch.stack([torch.where(block_t, grid(rotated + (base + s * ut)[:, None]), math.inf).amin(1)
                                for s in s_grid], 1)  # [n,S]
        touching = (mins < 0.002).numpy()
        touching |= is_pinch[:, None] & (s_grid[None] <= -depth_c[:, None])
        first = np.where(touching.any(1), touching.argmax(1), len(s_grid) - 1)
        s_best = s_grid[np.maximum(first - 1, 0)]
        aim_world = target + s_best[:, None] * u
        # MANO: v = R (v_rest − J0) + J0 + t; we want R (aim − J0) + J0 + t = aim_world
        j0 = k.rest_joints[0]
        transl = aim_world - np.einsum("nij,nj->ni", rot, aim - j0) - j0
        return dict(u=u, target=target, shape=shape_ids, open=open_p, closed=closed_p, rot=rot, transl=transl)

    # -- closing (GraspIt's auto-grasp) ----------------------------------------------------------------------------

    def _close(self, grid: SDFGrid, go: torch.Tensor, tr: torch.Tensor, open_p: np.ndarray, closed_p: np.ndarray):
        k = self.kit
        n = len(open_p)
        lo = torch.as_tensor(open_p, dtype=torch.float32)
        delta = torch.as_tensor(closed_p - open_p, dtype=torch.float32) / self.cfg.close_steps
        params = lo.clone()
        moving = torch.ones(n, N_PARAMS, dtype=torch.bool)
        # which parameters move each link: a link stops with its own and the proximal joints' parameters
        link_params = link_parameters()
        link_of = torch.as_tensor(k.link)
        for _ in range(self.cfg.close_steps):
            trial = params + delta * moving
            with torch.no_grad():
                v, _ = k.forward(go, tr, trial)
                sd = grid(v)  # [n,V]
            # per link: min distance
            link_min = torch.full((n, 16), math.inf).scatter_reduce(1, link_of.expand(n, -1), sd, reduce="amin")
            hit = link_min < 0.0015
            stop = torch.zeros(n, N_PARAMS, dtype=torch.bool)
            for link, cols in link_params.items():
                if link == 0:
                    continue
                stop[:, cols] |= hit[:, link:link + 1]
            too_deep = link_min < -0.001
            bad = torch.zeros(n, N_PARAMS, dtype=torch.bool)
            for link, cols in link_params.items():
                if link == 0:
                    continue
                bad[:, cols] |= too_deep[:, link:link + 1]
            params = torch.where(bad, params, trial)  # a step that pushed a link in is not taken
            moving &= ~stop
            if not moving.any():
                break
        return params

    # -- refinement -----------------------------------------------------------------------------------------------

    def _refine(self, grid: SDFGrid, go: torch.Tensor, tr: torch.Tensor, params: torch.Tensor, prior: torch.Tensor,
                active: torch.Tensor, palm_contact: torch.Tensor, iterations: int | None = None, lr_scale: float = 1.0,
                pen_scale: float = 1.0):
        k, cfg = self.kit, self.cfg
        go = go.clone().requires_grad_(True)
        tr = tr.clone().requires_grad_(True)
        params = params.clone().requires_grad_(True)
        opt = torch.optim.Adam([{"params": [go], "lr": cfg.lr_orient * lr_scale},
                                {"params": [tr], "lr": cfg.lr_transl * lr_scale},
                                {"params": [params], "lr": cfg.lr_params * lr_scale}])
        thumb = FINGERS.index("thumb")
        for _ in range(cfg.iterations if iterations is None else iterations):
            opt.zero_grad()
            v, j = k.forward(go, tr, params)
            sd = grid(v)
            loss = self._loss(grid, v, j, sd, params, prior, active, palm_contact, thumb, pen_scale)
            loss.sum().backward()
            opt.step()
            with torch.no_grad():
                params.copy_(k.fingers.clamp(params))
        return go.detach(), tr.detach(), params.detach()

    def _loss(self, grid, v, j, sd, params, prior, active, palm_contact, thumb, pen_scale=1.0):
        cfg = self.cfg
        pen = torch.relu(-0.0002 - sd)  # touching and a little sinking in are free
        l_pen = pen_scale * (cfg.w_pen * (pen ** 2).sum(1) + 30.0 * pen.amax(1))
        # contact attraction: each active finger's nearest inner vertex onto the surface
        mins, args = [], []
        for r in self._regions:
            m, a = sd[:, r].min(1)
            mins.append(m)
            args.append(r[a])
        mins = torch.stack(mins, 1)  # [B,5]
        l_contact = cfg.w_contact * ((mins.clamp_min(0) ** 2) * active).sum(1)
        pm = sd[:, self._palm].min(1).values
        l_contact = l_contact + cfg.w_contact * palm_contact * pm.clamp_min(0) ** 2
        # all inner vertices near the surface: a gentle pull, for snug, broad contact
        si = sd[:, self._inner]
        near = (si < 0.02) & (si > 0)
        l_inner = cfg.w_inner * (si.clamp_min(0) * near).sum(1) / 100
        # thumb opposition: the thumb's contact normal against the mean of the other active fingers' normals
        idx = torch.stack(args, 1)  # [B,5]
        pts = torch.gather(v, 1, idx[..., None].expand(-1, -1, 3))
        nrm = grid.normal(pts)
        others = active.clone()
        others[:, thumb] = 0
        mean_n = (nrm * others[..., None]).sum(1) / others.sum(1, keepdim=True).clamp_min(1)
        l_opp = cfg.w_opposition * (1 + (nrm[:, thumb] * mean_n).sum(-1))
        # balance: the inward normals at the active contacts (and the palm's) should be able to cancel out
        pidx = self._palm[sd[:, self._palm].argmin(1)]
        pn = grid.normal(v[torch.arange(len(v)), pidx])
        total = (nrm * active[..., None]).sum(1) + pn * palm_contact[:, None]
        count = active.sum(1) + palm_contact
        l_opp = l_opp + cfg.w_balance * (total.norm(dim=-1) / count) ** 2
        # finger-finger collisions: spheres on the bones of different fingers
        l_self = cfg.w_self * _self_collision(j, v, self.kit.tip_ids)
        l_prior = cfg.w_prior * ((params - prior) ** 2).sum(1)
        return l_pen + l_contact + l_inner + l_opp + l_self + l_prior

    def _relax(self, grid: SDFGrid, go: torch.Tensor, tr: torch.Tensor, params: torch.Tensor, limit: float = 0.0007):
        """Undo small residual penetrations: a finger link deeper than ``limit`` opens its own joint a little, a
        palm that is too deep backs the hand off along the palm direction, a few steps."""
        k = self.kit
        n = len(params)
        link_of = torch.as_tensor(k.link)
        own = {link: cols[-1:] if link not in (1, 4, 7, 10, 13) else cols[:1]
               for link, cols in link_parameters().items() if link}
        for _ in range(self.cfg.relax_steps):
            with torch.no_grad():
                v, _ = k.forward(go, tr, params)
                sd = grid(v)
            link_min = torch.full((n, 16), math.inf).scatter_reduce(1, link_of.expand(n, -1), sd, reduce="amin")
            deep = link_min < -limit
            if not deep.any():
                break
            step = torch.zeros_like(params)
            for link, cols in own.items():
                step[:, cols] -= 0.04 * deep[:, link:link + 1]
            params = k.fingers.clamp(params + step)
            d = k.palm_direction(v)
            tr = tr - 0.0007 * d * deep[:, :1]
        return tr, params

    # -- acceptance -----------------------------------------------------------------------------------------------

    def check(self, vertices: np.ndarray, exact: MeshSDF, normals: MeshNormals,
              approx: np.ndarray | None = None) -> dict:
        """Acceptance check of one right hand [V,3] against the exact SDF (:mod:`service.training.synth.grasps`, step
        4), on the vertices and the face centroids. ``approx``: approximate signed distances of those points (the
        grid's); points farther than ``EXACT_BEYOND_M`` by it are not evaluated exactly (they can neither touch nor
        penetrate: the grid holds exact values near the surface)."""
        k, cfg = self.kit, self.cfg
        cent = vertices[k.faces].mean(1)
        pts = np.concatenate([vertices, cent])
        if approx is None:
            sd_all = exact.signed_distance(pts)
        else:
            sd_all = np.asarray(approx, dtype=np.float64).copy()
            near = sd_all < EXACT_BEYOND_M
            sd_all[near] = exact.signed_distance(pts[near])
        sd = sd_all[:len(vertices)]
        max_pen = float(max(0.0, -sd_all.min()))
        touch = sd <= cfg.contact
        fingers = np.array([bool(touch[k.finger_of_vertex == fi].any()) for fi in range(5)])
        # one contact per touching link: its deepest vertex, projected onto the surface
        pts, nrm = [], []
        for link in range(16):
            ids = np.nonzero(touch & (k.link == link))[0]
            if len(ids) == 0:
                continue
            order = ids[np.argsort(sd[ids])]
            picks = [order[0]]
            if link == 0 and len(order) > 1:  # the palm is large: add its contact vertex farthest from the first
                far = order[np.argmax(np.linalg.norm(vertices[order] - vertices[order[0]], axis=1))]
                picks.append(far)
            foot, n = normals.closest(vertices[picks])
            pts.append(foot)
            nrm.append(n)
        if pts:
            fc, eps = force_closure(np.concatenate(pts), np.concatenate(nrm), friction=cfg.friction)
        else:
            fc, eps = False, 0.0
        n_other = int(fingers[[0, 1, 2, 3]].sum())
        return {"max_penetration_m": max_pen, "contact_fingers": fingers, "force_closure": fc, "fc_epsilon": eps,
                "contact_ratio": float(np.mean(sd <= CONTACT_M)),
                "penetration_ok": max_pen <= cfg.max_penetration,
                "contact_ok": bool(fingers[4]) and n_other >= 2, "signed_distances": sd}

    # -- one object -----------------------------------------------------------------------------------------------

    def synthesize(self, mesh: trimesh.Trimesh, per_object: int, seed: int,
                   progress: Callable[[int], None] | None = None) -> ObjectResult:
        """Up to ``per_object`` accepted grasps for one (watertight, bbox-centred) mesh; deterministic in seed."""
        t0 = time.perf_counter()
        cfg, k = self.cfg, self.kit
        rng = np.random.Generator(np.random.PCG64(seed))
        exact = MeshSDF(mesh.vertices, mesh.faces)
        grid = SDFGrid(mesh, max_cells=cfg.grid_cells, seed=int(rng.integers(2**31)),
                       exact=exact if mesh.is_watertight else None)
        normals = MeshNormals(mesh)
        accepted: list[GraspRecord] = []
        rejected = {"penetration": 0, "contact": 0, "force_closure": 0, "prefilter": 0}
        n_cand = 0
        for round_ in range(cfg.max_rounds):
            if len(accepted) >= per_object or (round_ > 0 and not accepted):
                break  # done, or an object this hand can hardly hold: no more rounds on it
            init = self._initial(mesh, grid, cfg.candidates, rng)
            n = len(init["u"])
            if n == 0:
                continue
            n_cand += n
            go = torch.as_tensor(matrix_to_axis_angle(init["rot"]), dtype=torch.float32)
            tr = torch.as_tensor(init["transl"], dtype=torch.float32)
            params = self._close(grid, go, tr, init["open"], init["closed"])
            active = torch.as_tensor(np.array([[f in SHAPES[s].active for f in FINGERS] for s in init["shape"]]),
                                     dtype=torch.float32)
            palm_c = torch.as_tensor([float(SHAPES[s].palm_contact) for s in init["shape"]])
            go, tr, params = self._refine(grid, go, tr, params, params.clone(), active, palm_c)
            # squeeze: close once more from where the refinement left the fingers (links in contact stay)
            params = self._close(grid, go, tr, params.numpy().astype(np.float64), init["closed"])
            tr, params = self._relax(grid, go, tr, params)
            with torch.no_grad():
                v, _ = k.forward(go, tr, params)
                sd = grid(v)
            v = v.double().numpy()
            sd = sd.numpy()
            # cheap prefilter on the grid before the exact check: little penetration, thumb and two fingers near
            near = sd <= 0.003
            fingers = np.stack([near[:, k.finger_of_vertex == fi].any(1) for fi in range(5)], 1)
            pre = (sd.min(1) > -cfg.max_penetration - 0.002) & fingers[:, 4] & (fingers[:, :4].sum(1) >= 2)
            rejected["prefilter"] += int((~pre).sum())
            cent = torch.as_tensor(v[:, k.faces].mean(2), dtype=torch.float32)
            with torch.no_grad():
                sd_cent = grid(cent).numpy()
            for i in np.nonzero(pre)[0]:
                if len(accepted) >= per_object:
                    break
                res = self.check(v[i], exact, normals, approx=np.concatenate([sd[i], sd_cent[i]]))
                if not res["penetration_ok"]:
                    rejected["penetration"] += 1
                    continue
                if not res["contact_ok"]:
                    rejected["contact"] += 1
                    continue
                if not res["force_closure"]:
                    rejected["force_closure"] += 1
                    continue
                accepted.append(self._record(v[i], go[i].double().numpy(), tr[i].double().numpy(),
                                             params[i], init["u"][i], int(init["shape"][i]), res, normals,
                                             rng))
                if progress is not None:
                    progress(1)
        return ObjectResult(accepted, n_cand, rejected, time.perf_counter() - t0)

    def _record(self, v, go, tr, params, u, shape, res, normals: MeshNormals, rng) -> GraspRecord:
        k = self.kit
        hand_pose = k.fingers.pose(params[None].float())[0].double().numpy()
        ids = k.interaction_ids
        foot, _ = normals.closest(v[ids])
        inter = v[ids] - foot
        palm = k.palm_direction(v)
        rot = np.eye(3)
        if self.cfg.rotate_yaw:
            a = rng.uniform(0, 2 * np.pi)
            rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        j0 = k.rest_joints[0]
        go_w, tr_w = transform_mano(go, tr, rot, np.zeros(3), j0)
        return GraspRecord(
            global_orient=go_w, hand_pose=hand_pose, transl=tr_w, betas=np.zeros(10),
            palm_direction=rot @ palm, approach_direction=rot @ u, interaction=inter @ rot.T,
            object_rotation=rot, object_translation=np.zeros(3), shape=shape,
            max_penetration_m=res["max_penetration_m"], contact_fingers=res["contact_fingers"],
            contact_ratio=res["contact_ratio"], fc_epsilon=res["fc_epsilon"])


def _self_collision(j: torch.Tensor, v: torch.Tensor, tip_ids: np.ndarray, radius: float = 0.0085) -> torch.Tensor:
    """Overlap penalty of spheres along the bones of different fingers (long fingers only with their neighbours
    and the thumb) [B]."""
    tips = v[:, torch.as_tensor(tip_ids)]  # [B,5,3] in FINGERS order
    pts = []
    for fi, f in enumerate(FINGERS):
        a, b, c = FINGER_JOINTS[f]
        chain = [j[:, a], j[:, b], j[:, c], tips[:, fi]]
        seg = []
        for s in range(3):
            for t in (0.0, 0.5):
                seg.append(chain[s] + t * (chain[s + 1] - chain[s]))
        seg.append(chain[3])
        pts.append(torch.stack(seg, 1))  # [B,7,3]
    p = torch.stack(pts, 1)  # [B,5,7,3]
    b = p.shape[0]
    flat = p.reshape(b, -1, 3)
    d = torch.cdist(flat, flat)
    finger = torch.arange(5).repeat_interleave(7)
    pos = torch.arange(7).repeat(5)
    mask = (finger[:, None] != finger[None]) & (pos[:, None] > 1) & (pos[None] > 1)  # skip the knuckle area
    over = torch.relu(2 * radius - d) * mask
    return (over ** 2).sum((1, 2)) / 2
