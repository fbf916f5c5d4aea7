"""A lean MANO forward for zero betas: the few batched operations that RefineNet's iterations and the polish need.

The ``smplx`` forward (and a joint-by-joint chain) costs hundreds of tiny tensor operations per call. This forward
chains the kinematic tree one depth level at a time (MANO: root, then five fingers × three levels, so three batched
products) and skins in a single matrix product, by writing linear-blend skinning as

    v'_i = Σ_k w_ik (G_k (v_i − J_k) + P_k) = Σ_{k,c} w_ik (v_i − J_k)_c · G_k[:, c] + Σ_k w_ik P_k

— linear in the joints' global affine transforms (G_k, P_k), with coefficients w_ik (v_i − J_k) that depend only on
the rest mesh and are precomputed. Pose blend shapes (zero for the stand-in hand) add Σ_k w_ik G_k Δv_i where an
asset has them. Same vertices as the ``smplx`` MANO forward to float round-off (tested). The polish's gradient
steps and the snap pose the hand with compiled loops instead (:mod:`service.core.bodies.skinning_kernels`).
"""

from __future__ import annotations

import torch

from service.core.bodies.kinematics import depth_levels


class SkinnedHand(torch.nn.Module):
    """The MANO forward for zero betas, right-hand parameters in, vertices out: (go [B,3], hp [B,45], tr [B,3]) →
    [B,V,3]. ``model`` is an ``smplx`` MANO module (or anything with its buffers)."""

    def __init__(self, model) -> None:
        super().__init__()
        v = model.v_template.detach().float()
        j = model.J_regressor.detach().float() @ v  # [J,3] rest joints
        w = model.lbs_weights.detach().float()  # [V,J]
        parents = [int(p) for p in model.parents.detach().long().tolist()]
        levels = depth_levels(parents)
        order = [k for lvl in levels for k in lvl]
        if sorted(order) != list(range(len(parents))):
            raise ValueError("the kinematic tree has joints not reachable from the root")
        pos = {k: i for lvl in levels for i, k in enumerate(lvl)}
        self.register_buffer("order", torch.tensor(order, dtype=torch.long))
        self.register_buffer("joint_rows", torch.argsort(self.order))  # level order → MANO's joint order
        # per level: its slice of ``order`` and the positions of its parents in the level above (None where a
        # slice or a broadcast of the level above gives them)
        self.slices: list[tuple[int, int]] = []
        self.gathers: list[torch.Tensor | None] = []
        start = 1
        for d in range(1, len(levels)):
            par = [pos[parents[k]] for k in levels[d]]
            aligned = len(levels[d - 1]) == 1 or par == list(range(len(levels[d - 1])))
            self.slices.append((start, start + len(par)))
            self.gathers.append(None if aligned else torch.tensor(par, dtype=torch.long))
            start += len(par)
        j_rel = j.clone()
        j_rel[1:] = j[1:] - j[parents[1:]]
        # the transposed local transforms [[Rᵀ, 0], [J_rel, 1]] (level order) are _rodrigues_map(features) + this
        bottom = torch.zeros(len(j), 4, 4)
        bottom[:, 3, :3], bottom[:, 3, 3] = j_rel, 1.0
        self.register_buffer("bottom", bottom[order])
        self.register_buffer("rodrigues_map", _rodrigues_map())
        # skinning coefficients: w_ik (v_i − J_k)_c for c < 3, w_ik for c = 3, joints in level order → [V, 4J]
        wo, jo = w[:, order], j[order]
        coef = torch.cat([wo[:, :, None] * (v[:, None, :] - jo[None]), wo[:, :, None]], 2)
        self.register_buffer("coef", coef.reshape(len(v), -1))
        posedirs = model.posedirs.detach().float()
        has_pd = bool(posedirs.abs().max() > 0)
        if has_pd:  # rows of (R_j − I) row-major, joint order → of (R_jᵀ − I) row-major, level order
            rows = [(k - 1) * 9 + r * 3 + c for k in order[1:] for c in range(3) for r in range(3)]
            posedirs = posedirs[rows]
        self.register_buffer("posedirs", posedirs if has_pd else torch.zeros(0))  # [9(J−1), 3V]
        self.register_buffer("w_ordered", wo if has_pd else torch.zeros(0))
        self.register_buffer("eye", torch.eye(3))
        self.n_joints = len(parents)
        self.parents = parents
        self.vertex_link = w.argmax(1).numpy()  # each vertex's dominant joint
        # the rest hand in MANO's own terms (joint order), for compiled searches that pose a few vertices at a time
        self.rest_vertices, self.rest_joints = v.double().numpy(), j.double().numpy()
        self.lbs_weights = w.double().numpy()
        self.pose_dirs = model.posedirs.detach().double().numpy() if has_pd else None  # [9(J−1), 3V]

    def forward(self, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
        """Vertices [B,V,3] of the posed hand (axis-angle root and finger rotations, translation); differentiable."""
        return self._posed(self._local(go, hp), tr)

    def posed(self, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertices [B,V,3] and joints [B,J,3] (MANO's joint order) of the posed hand; differentiable."""
        vertices, g = self._skinned(self._local(go, hp), tr)
        return vertices, g[:, self.joint_rows, 3]

    def from_rotations(self, rot: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
        """Vertices [B,V,3] from the joints' local rotation matrices [B,J,3,3] (MANO's joint order: root, then
        the fingers) and the translation: no axis-angle round trip for callers that hold matrices."""
        local_t = torch.nn.functional.pad(rot[:, self.order].transpose(2, 3), (0, 1, 0, 1)) + self.bottom
        return self._posed(local_t, tr)

    def _posed(self, local_t: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
        """Transposed local transforms [B,J,4,4] (level order) and translation → vertices [B,V,3]."""
        return self._skinned(local_t, tr)[0]

    def _skinned(self, local_t: torch.Tensor, tr: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertices [B,V,3] and the global transforms [B,J,4,3] (level order; row 3 is the posed joint)."""
        b, nj = local_t.shape[0], self.n_joints
        g = self._chain(local_t, tr)
        out = self._skin(g)
        if self.posedirs.numel():
            feat = (local_t[:, 1:, :3, :3] - self.eye).reshape(b, -1)
            dv = (feat @ self.posedirs).reshape(b, -1, 3)  # pose corrective of each vertex
            blend = (self.w_ordered @ g[:, :, :3].reshape(b, nj, 9)).reshape(b, -1, 3, 3)  # Σ_k w_ik G_kᵀ
            out = out + (dv[..., None] * blend).sum(2)
        return out, g

    def _local(self, go: torch.Tensor, hp: torch.Tensor) -> torch.Tensor:
        """Axis-angle root and finger rotations → the transposed local transforms [B,J,4,4] in level order."""
        aa = torch.cat([go, hp], 1).reshape(go.shape[0], self.n_joints, 3)[:, self.order]
        return (_rodrigues_features(aa) @ self.rodrigues_map).view(go.shape[0], self.n_joints, 4, 4) + self.bottom

    def _chain(self, local_t: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
        """Transposed local transforms [B,J,4,4] → transposed global affine transforms [[G_kᵀ], [P_k]] [B,J,4,3];
        the translation joins the root's P."""
        glob = [local_t[:, :1, :, :3] + torch.nn.functional.pad(tr[:, None, None], (0, 0, 3, 0))]
        for (s, e), gather in zip(self.slices, self.gathers, strict=True):
            parent = glob[-1] if gather is None else glob[-1][:, gather]
            glob.append(local_t[:, s:e] @ parent)
        return torch.cat(glob, 1)

    def _skin(self, g: torch.Tensor) -> torch.Tensor:
        """Global transforms [B,J,4,3] → vertices [B,V,3]: one [V,4J] x [4J,3B] product (a batched matmul against
        [B,4J,3] is several times slower at B = 16)."""
        b = g.shape[0]
        g2 = g.reshape(b, -1, 3).transpose(0, 1).reshape(-1, 3 * b)
        return (self.coef @ g2).view(-1, b, 3).transpose(0, 1).contiguous()


def _rodrigues_features(aa: torch.Tensor) -> torch.Tensor:
    """Axis-angle [..., 3] → [..., 13]: cos θ, (sin θ/θ)·ω, ((1 − cos θ)/θ²)·ωωᵀ, the terms of Rodrigues' formula
    R = cos θ·I + (sin θ/θ)·[ω]× + ((1 − cos θ)/θ²)·ωωᵀ. (1 − cos θ)/θ² is computed as 2·(sin(θ/2)/θ)², which
    stays accurate and differentiable down to θ = 0 (θ is clamped at 1e-12 there)."""
    theta = (aa * aa).sum(-1, keepdim=True).clamp_min(1e-24).sqrt()
    half = torch.sin(0.5 * theta) / theta
    outer = (aa[..., :, None] * aa[..., None, :]).flatten(-2)
    return torch.cat([torch.cos(theta), aa * (torch.sin(theta) / theta), outer * (2.0 * half * half)], -1)


def _rodrigues_map() -> torch.Tensor:
    """[13, 16]: :func:`_rodrigues_features` → Rᵀ in the top-left of a row-major 4×4 (zeros elsewhere)."""
    m = torch.zeros(13, 4, 4)
    skew = {(0, 1): (2, -1.0), (0, 2): (1, 1.0), (1, 0): (2, 1.0), (1, 2): (0, -1.0), (2, 0): (1, -1.0),
            (2, 1): (0, 1.0)}  # [ω]×[i, j] = sign · ω[axis]
    for r in range(3):
        for c in range(3):  # entry (r, c) of Rᵀ is R[c, r]
            if r == c:
                m[0, r, c] = 1.0
            else:
                axis, sign = skew[(c, r)]
                m[1 + axis, r, c] = sign
            m[4 + 3 * c + r, r, c] = 1.0
    return m.reshape(13, 16)
