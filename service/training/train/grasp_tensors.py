"""Training tensors for CGrasp and RefineNet from a synthesised grasp set, with rotation augmentation.

Every grasp of ``datasets/grasps`` is moved into the canonical frame of its object (the procedural mesh as
``objects.generate`` builds it: bbox-centred, z-up), where everything rotation-invariant is computed once: the GT
hand vertices, the unsigned hand→object distances (h2o, one per hand vertex), the signed object→hand distances
(o2h, one per object point, signed with the GT hand's vertex normals, research notes §5.1) and the 99x3
interaction field (hand vertex − nearest object point, §3.2). The object points are CGrasp's (2048 mesh vertices
drawn with ``RandomState(100)``, :func:`service.core.nets.bps.prepare_object_points`).

Rotation augmentation: each object gets ``K`` rotations S_k (index 0 the identity; in ``"mixed"`` mode the first
half are random yaws, i.e. upright objects as they rest in the world, the rest uniform over SO(3)) and the BPS
encoding of S_k·points is computed once per (object, k) and cached under ``~/.cache/grasp-service`` (never in the
repository). A training sample is (grasp, k): object, hand, field and direction all turned by S_k.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.spatial import cKDTree
from smplx.lbs import lbs
from torch import nn

from service.core import rotations
from service.core.bodies.palm import palm_direction
from service.core.nets import bps as bps_mod
from service.core.nets.cgrasp import interaction_field

if TYPE_CHECKING:
    from service.core.bodies.models import ManoHand

CACHE_FORMAT = "grasp-tensors-v1"


def cache_dir() -> Path:
    """Where the per-split tensors (BPS under rotations, GT distances) are cached: outside the repository."""
    root = os.environ.get("GRASP_CACHE_DIR") or Path.home() / ".cache" / "grasp-service"
    return Path(root) / "train_grasps"


class HandLayer(nn.Module):
    """Differentiable MANO (flat hand mean, zero betas) driven by joint rotation matrices, so training needs no
    axis-angle round trip: rotmats [B,16,3,3] (root first) + transl [B,3] → vertices [B,V,3]. Same result as
    the ``smplx`` MANO forward with the equivalent axis-angle pose."""

    def __init__(self, hand: ManoHand) -> None:
        super().__init__()
        m = hand.model
        for name in ("v_template", "shapedirs", "posedirs", "J_regressor", "lbs_weights"):
            self.register_buffer(name, getattr(m, name).detach().float().clone())
        self.register_buffer("parents", m.parents.detach().clone())
        self.register_buffer("faces", torch.as_tensor(np.asarray(hand.faces, dtype=np.int64)))
        self.register_buffer("edges", _unique_edges(np.asarray(hand.faces, dtype=np.int64)))
        self.register_buffer("j0", (self.J_regressor @ self.v_template)[0].clone())  # rest root joint
        self.n_verts = int(self.v_template.shape[0])

    def forward(self, rotmats: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
        b = rotmats.shape[0]
        betas = torch.zeros(b, self.shapedirs.shape[-1], dtype=rotmats.dtype, device=rotmats.device)
        verts, _ = lbs(betas, rotmats.reshape(b, -1, 3, 3), self.v_template, self.shapedirs, self.posedirs,
                       self.J_regressor, self.parents, self.lbs_weights, pose2rot=False)
        return verts + transl[:, None]

    def from_axis_angle(self, global_orient: torch.Tensor, hand_pose: torch.Tensor,
                        transl: torch.Tensor) -> torch.Tensor:
        """RefineNet's ``HandModel`` signature: axis-angle (global [B,3], fingers [B,45]) + transl → vertices."""
        b = global_orient.shape[0]
        aa = torch.cat([global_orient, hand_pose], dim=1).reshape(b, 16, 3)
        return self(rotations.axis_angle_to_matrix(aa), transl)

    def vertex_normals(self, verts: torch.Tensor) -> torch.Tensor:
        """Area-weighted vertex normals [B,V,3] (outward for a consistently wound mesh)."""
        return vertex_normals(verts, self.faces)


def _unique_edges(faces: np.ndarray) -> torch.Tensor:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return torch.as_tensor(e, dtype=torch.long)


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals of meshes [B,V,3] with faces [F,3] → [B,V,3]."""
    tri = verts[:, faces]  # [B,F,3,3]
    fn = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    vn = torch.zeros_like(verts)
    for k in range(3):
        vn = vn.index_add(1, faces[:, k], fn)
    return vn / vn.norm(dim=-1, keepdim=True).clamp_min(1e-12)


@torch.no_grad()
def nearest_indices(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For point sets a [B,n,3], b [B,m,3]: index of the nearest b for each a [B,n] and of the nearest a for each
    b [B,m] (exact, by kd-trees: on one CPU thread far cheaper than a [B,n,m] distance matrix and its argmins)."""
    an, bn = a.detach().cpu().numpy(), b.detach().cpu().numpy()
    ia = np.empty(an.shape[:2], dtype=np.int64)
    ib = np.empty(bn.shape[:2], dtype=np.int64)
    for i in range(len(an)):
        _, ia[i] = cKDTree(bn[i]).query(an[i], k=1)
        _, ib[i] = cKDTree(an[i]).query(bn[i], k=1)
    return torch.from_numpy(ia).to(a.device), torch.from_numpy(ib).to(a.device)


def gather_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points [B,m,3] at idx [B,n] → [B,n,3]."""
    return torch.gather(points, 1, idx[..., None].expand(-1, -1, points.shape[-1]))


@dataclass
class HandObjectDistances:
    """Distances between a hand and object points (differentiable in the hand vertices)."""

    h2o: torch.Tensor  # [B,V] unsigned hand vertex → nearest object point
    h2o_signed: torch.Tensor  # [B,V] the same, negative where the vertex is behind the nearest point's normal
    o2h: torch.Tensor  # [B,P] object point → nearest hand vertex, signed by that vertex's normal (+ outside)


def hand_object_distances(verts: torch.Tensor, points: torch.Tensor, point_normals: torch.Tensor,
                          hand_normals: torch.Tensor) -> HandObjectDistances:
    """h2o, signed h2o and signed o2h of hands [B,V,3] against object points [B,P,3] (normals [B,P,3])."""
    ih, io = nearest_indices(verts, points)
    off = verts - gather_points(points, ih)
    h2o = off.norm(dim=-1)
    side = (off * gather_points(point_normals, ih)).sum(-1)
    h2o_signed = torch.where(side < 0, -h2o, h2o)
    diff = points - gather_points(verts, io)
    o2h_abs = diff.norm(dim=-1)
    sign = torch.sign((diff * gather_points(hand_normals, io)).sum(-1))
    o2h = torch.where(sign < 0, -o2h_abs, o2h_abs)
    return HandObjectDistances(h2o=h2o, h2o_signed=h2o_signed, o2h=o2h)


def _object_rotations(k: int, mode: str, rng: torch.Generator) -> torch.Tensor:
    if mode not in ("mixed", "so3", "yaw"):
        raise ValueError("rotation mode must be 'mixed', 'so3' or 'yaw'")
    n_yaw = {"mixed": k // 2, "so3": 1, "yaw": k}[mode]
    yaw = torch.rand(k, generator=rng, dtype=torch.float64) * 2 * torch.pi
    yaw[0] = 0.0
    c, s = torch.cos(yaw), torch.sin(yaw)
    rz = torch.zeros(k, 3, 3, dtype=torch.float64)
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    out = rotations.random_rotation_matrices(k, generator=rng, dtype=torch.float64)
    out[:n_yaw] = rz[:n_yaw]
    return out


@dataclass
class GraspTensors:
    """One split of the grasp set in canonical object frames, plus the BPS of every object under K rotations."""

    split: str
    object_ids: list[str]
    points: torch.Tensor  # [O,P,3] canonical object points (bbox-centred)
    point_normals: torch.Tensor  # [O,P,3]
    rotations: torch.Tensor  # [O,K,3,3] augmentation rotations S_k (k=0: identity)
    bps: torch.Tensor  # [O,K,4096] BPS of S_k·points
    obj: torch.Tensor  # [N] object row
    verts: torch.Tensor  # [N,V,3] GT hand vertices, canonical frame
    rotmats: torch.Tensor  # [N,16,3,3] GT joint rotations (root in the canonical frame)
    transl: torch.Tensor  # [N,3] GT MANO transl, canonical frame
    h2o: torch.Tensor  # [N,V]
    o2h: torch.Tensor  # [N,P]
    field: torch.Tensor  # [N,99,3] canonical
    palm: torch.Tensor  # [N,3] CGrasp direction condition (palm direction), canonical
    shape: torch.Tensor  # [N] the grasp's pre-shape id
    manifest_sha256: str
    source: dict

    def __len__(self) -> int:
        return int(self.obj.shape[0])

    @property
    def n_rotations(self) -> int:
        return int(self.rotations.shape[1])

    def batch(self, idx: torch.Tensor, k: torch.Tensor, j0: torch.Tensor) -> dict[str, torch.Tensor]:
        """Samples (grasp idx [B], rotation k [B]) in the rotated object frame S_k: every tensor a network or a
        loss needs. ``j0`` is the hand's rest root joint (to move MANO's transl with the rotation)."""
        o = self.obj[idx]
        s = self.rotations[o, k]  # [B,3,3]
        st = s.transpose(1, 2)
        root = s @ self.rotmats[idx, 0]
        rotmats = torch.cat([root[:, None], self.rotmats[idx, 1:]], dim=1)
        transl = ((j0 + self.transl[idx])[:, None] @ st)[:, 0] - j0
        return {
            "bps": self.bps[o, k], "points": self.points[o] @ st, "point_normals": self.point_normals[o] @ st,
            "verts": self.verts[idx] @ st, "field": self.field[idx] @ st, "palm": (self.palm[idx][:, None] @ st)[:, 0],
            "h2o": self.h2o[idx], "o2h": self.o2h[idx], "rotmats": rotmats, "transl": transl, "rotation": s,
        }


def _manifest_sha(directory: Path, split: str) -> str:
    return hashlib.sha256((directory / f"manifest_{split}.json").read_bytes()).hexdigest()


def build_grasp_tensors(directory: str | Path, split: str, hand_layer: HandLayer, annotations: dict, *,
                        n_rotations: int = 32, rotation_mode: str = "mixed", seed: int = 0,
                        basis: np.ndarray | None = None, use_cache: bool = True,
                        progress: Callable[[int], object] | None = None) -> GraspTensors:
    """Load ``split`` of a grasp set (checked against its manifest), rebuild its objects and compute (or read from
    the cache) the canonical-frame tensors and the BPS under ``n_rotations`` seeded rotations per object."""
    from service.procedural.catalogue import resolve_spec
    from service.procedural.objects import generate
    from service.training.synth.grasps import load_grasps

    d = Path(directory)
    basis = bps_mod.load_basis() if basis is None else basis
    msha = _manifest_sha(d, split)
    key = hashlib.sha256(json.dumps([CACHE_FORMAT, msha, hashlib.sha256(basis.tobytes()).hexdigest(), n_rotations,
                                     rotation_mode, seed, hand_layer.n_verts]).encode()).hexdigest()[:20]
    path = cache_dir() / f"{split}_{key}.pt"
    if use_cache and path.is_file():
        data = torch.load(path, map_location="cpu", weights_only=True)
        return GraspTensors(split=split, object_ids=list(data.pop("object_ids_json").split("\n")),
                            manifest_sha256=msha, source={"dir": str(d), "cache": str(path)}, **data)
    g, manifest = load_grasps(d, split)
    used = sorted(set(int(i) for i in g["object_index"]))
    entries = [manifest["objects"][i] for i in used]
    row = {oi: r for r, oi in enumerate(used)}
    rng = torch.Generator().manual_seed(seed)
    pts, nrm, rots, codes = [], [], [], []
    for e in entries:
        obj = generate(resolve_spec(e["object_id"], manifest["object_seed"]))
        if obj.content_hash() != e["content_sha256"]:
            raise ValueError(f"{e['object_id']}: rebuilt mesh does not match the manifest's content hash")
        mesh = obj.mesh
        prep = bps_mod.prepare_object_points(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        _, vi = cKDTree(np.asarray(mesh.vertices)).query(prep.points, k=1)
        pts.append(prep.points)
        nrm.append(np.asarray(mesh.vertex_normals)[vi])
        s = _object_rotations(n_rotations, rotation_mode, rng)
        rots.append(s.numpy())
        codes.append(bps_mod.encode(np.einsum("kij,pj->kpi", s.numpy(), prep.points), basis))
        if progress is not None:
            progress(1)
    points = torch.as_tensor(np.stack(pts), dtype=torch.float32)
    normals = torch.as_tensor(np.stack(nrm), dtype=torch.float32)
    obj_row = torch.as_tensor([row[int(i)] for i in g["object_index"]], dtype=torch.long)
    # GT hands: dataset world frame (object posed by world = R·v + t) → canonical object frame
    r_obj = torch.as_tensor(g["object_rotation"], dtype=torch.float32)
    t_obj = torch.as_tensor(g["object_translation"], dtype=torch.float32)
    aa = torch.cat([torch.as_tensor(g["global_orient"]), torch.as_tensor(g["hand_pose"])], 1).float().reshape(-1, 16, 3)
    rotmats = rotations.axis_angle_to_matrix(aa)
    rt = r_obj.transpose(1, 2)
    rotmats[:, 0] = rt @ rotmats[:, 0]
    j0 = hand_layer.j0
    transl = ((j0 + torch.as_tensor(g["transl"]).float() - t_obj)[:, None] @ r_obj)[:, 0] - j0
    with torch.no_grad():
        verts = hand_layer(rotmats, transl)
        p = points[obj_row]
        dist = hand_object_distances(verts, p, normals[obj_row], hand_layer.vertex_normals(verts))
        ann = annotations["mano"]
        field = interaction_field(verts, p, ann["interaction_vertices"])
        palm = palm_direction(verts, tuple(ann["palm_direction_vertices"]))
    data = {
        "points": points, "point_normals": normals, "rotations": torch.as_tensor(np.stack(rots), dtype=torch.float32),
        "bps": torch.as_tensor(np.stack(codes), dtype=torch.float32), "obj": obj_row, "verts": verts,
        "rotmats": rotmats, "transl": transl, "h2o": dist.h2o, "o2h": dist.o2h, "field": field, "palm": palm,
        "shape": torch.as_tensor(g["shape"].astype(np.int64)),
    }
    if use_cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({**data, "object_ids_json": "\n".join(e["object_id"] for e in entries)}, path)
    return GraspTensors(split=split, object_ids=[e["object_id"] for e in entries], manifest_sha256=msha,
                        source={"dir": str(d), "cache": str(path) if use_cache else None}, **data)


def contact_weights(tensors: GraspTensors, radius: float = 0.005, floor: float = 0.05) -> torch.Tensor:
    """Per-vertex weights [V] in [floor, 1] playing the part of GRAB's ``rhand_weight`` (contact likelihood): how
    often each hand vertex lies within ``radius`` of the object in the training grasps, scaled to a maximum of 1."""
    freq = (tensors.h2o < radius).float().mean(0)
    return floor + (1 - floor) * freq / freq.max().clamp_min(1e-9)
