"""Grasp generation, the entry point of the CGrasp stage: CGrasp → RefineNet → polish → MANO in the world frame.

Frames. The networks see the object the way CGrasp's inference prepares it (research notes §2.3, §6; see
:class:`~service.core.grasp.object.GraspObject`). A right hand's network frame is world − origin; a left hand is
solved as the x-mirror of that problem (DESIGN §3): object, direction and the result are mirrored, the right-hand
networks and MANO_RIGHT run unchanged, and the result is converted to real MANO_LEFT parameters (posing the left
model gives the mirrored mesh). The API's approach direction points from the object towards the hand; the network's
condition is its negation (:func:`service.core.nets.cgrasp.direction_condition`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, TypeVar

import numpy as np
import torch
import trimesh

from service.core import metrics as metrics_mod
from service.core.cache import once_per
from service.core.geometry.distance_field import ReceptacleDistanceField
from service.core.geometry.plane_grid import PlaneGrid
from service.core.grasp.adam_steps import adam_polish
from service.core.grasp.hand import HandSpec, hand_spec
from service.core.grasp.object import MIRROR, GraspObject, prepare_object
from service.core.grasp.polish import PolishConfig, polish_grasps
from service.core.grasp.refine import refine_grasps
from service.core.grasp.snap import snap_grasps
from service.core.nets.cgrasp import direction_condition

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle

log = logging.getLogger("service.core")
T = TypeVar("T")

NETWORKS = ("cgrasp", "cgrasp_baseline")
CONDITIONED = {"cgrasp": True, "cgrasp_baseline": False}
METRIC_OUTSIDE_CAP_M = 0.005  # > the contact threshold (1 mm): see grasp_metrics


@dataclass
class GraspSet:
    """N grasps of one object, in the world frame of the request."""

    side: str
    mano: list[dict]  # per grasp: global_orient[3], hand_pose[45], transl[3], betas[10], side, body_model
    vertices: np.ndarray  # [N, V, 3] world
    faces: np.ndarray  # [F, 3] hand faces of this side (wrist closed when the asset allows)
    approach_direction: np.ndarray  # [N, 3] requested (API sense: object → hand)
    palm_direction: np.ndarray  # [N, 3] achieved (out of the palm, towards the object)
    direction_error_deg: np.ndarray  # [N] angle between palm direction and −approach direction
    metrics: list[dict]  # per grasp: contact_ratio, penetration_pct, max_depth_mm, penetration_depth_mm (or None)
    sdf: dict  # how signed distances were computed (method, watertight, repairs)
    network: str
    refined: bool
    polished: bool
    models: dict = field(default_factory=dict)  # network and hand asset ids used
    timing_ms: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------------------------
# Steps
# ------------------------------------------------------------------------------------------------------------------

def _mano(model: torch.nn.Module, go: torch.Tensor, hp: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
    return model(global_orient=go, hand_pose=hp, transl=tr, betas=torch.zeros(len(go), 10, dtype=go.dtype)).vertices


def to_world_mano(hand: HandSpec, obj: GraspObject, side: str, go: np.ndarray, hp: np.ndarray,
                  tr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame MANO parameters of the side's model from right-hand network-frame parameters [B, ·].

    Right: the frame differs by a translation only. Left (DESIGN §3): rotations (x, y, z) → (x, −y, −z) and
    transl = M·(J0ʳ + transl) − J0ˡ + origin, so that posing MANO_LEFT gives M·(right vertices) + origin."""
    if side == "right":
        return go, hp, tr + obj.origin
    flip = np.array([1.0, -1.0, -1.0])
    go_l = go * flip
    hp_l = (hp.reshape(-1, 15, 3) * flip).reshape(-1, 45)
    tr_l = (hand.j0["right"] + tr) * MIRROR - hand.j0["left"] + obj.origin
    return go_l, hp_l, tr_l


def grasp_metrics(obj: GraspObject, vertices: np.ndarray, approach: np.ndarray, *,
                  with_depth: bool = False) -> list[dict]:
    """DESIGN §7 per-grasp figures against the object (world frame): contact ratio, penetration %, max depth, and
    (``with_depth``) penetration depth along the approach direction (else None: its sphere tracing is slow)."""
    n, v = vertices.shape[:2]
    # outside distances past the contact threshold change no figure: capped, their search is cut short
    sd = obj.signed_distance(vertices.reshape(-1, 3), outside_max=METRIC_OUTSIDE_CAP_M).reshape(n, v)
    out = []
    for i in range(n):
        if not with_depth:
            depth = None
        elif (sd[i] < 0).any():
            depth = float(metrics_mod.penetration_depth_mm(vertices[i], approach[i], obj))
        else:
            depth = 0.0
        out.append({"contact_ratio": metrics_mod.contact_ratio(sd[i]),
                    "penetration_pct": metrics_mod.penetration_percentage(sd[i]),
                    "max_depth_mm": metrics_mod.max_penetration_depth_mm(sd[i]),
                    "penetration_depth_mm": depth})
    return out


# ------------------------------------------------------------------------------------------------------------------
# The entry point
# ------------------------------------------------------------------------------------------------------------------

def warm_up(bundle: ModelBundle) -> float | None:
    """Compile the polish's kernels, or load them from numba's cache (``service/core/__pycache__``), so that the
    first request does not wait for them: about 20 s on a fresh checkout, 0.4 s after. Returns the seconds, or None
    (logged) when it failed: then only the first grasp pays for it (missing hand assets are reported there)."""
    try:
        return _warm_up(bundle)
    except Exception:
        log.exception("warming the grasp kernels failed")
        return None


def _warm_up(bundle: ModelBundle) -> float:
    t0 = time.perf_counter()
    spec = hand_spec(bundle)
    go, hp, tr = torch.zeros(1, 3), torch.zeros(1, 45), torch.zeros(1, 3)
    target = spec.palm_direction(spec.skinned(go, hp, tr))
    surface = PlaneGrid.half_space(-target[0].numpy(), 1.0)  # a plane far from the hand
    c = PolishConfig(steps=1)
    snap_grasps(spec.skinned, spec.palm_pair, surface, go, hp, tr, replace(c.snap, rounds=1))
    adam_polish(spec.skinned, spec.palm_pair, spec.inner, surface, go, hp, tr, target, **c.adam_arguments())
    seconds = time.perf_counter() - t0
    log.info("grasp kernels ready in %.1f s", seconds)
    return seconds


def generate_grasps(bundle: ModelBundle, object_mesh: trimesh.Trimesh, approach_directions: np.ndarray,
                    hand: str = "right", *,
                    seed: int = 0, refine: bool = True, polish: bool = True, network: str = "cgrasp",
                    receptacle_sdf: ReceptacleDistanceField | None = None,
                    object_pose: tuple[np.ndarray, np.ndarray] | None = None, with_metrics: bool = True,
                    depth_along_approach: bool = False, polish_config: PolishConfig | None = None) -> GraspSet:
    """N grasps of ``object_mesh`` (world frame), one per approach direction [N, 3] (unit, object → hand).

    ``object_pose`` (R, t) says the mesh was posed as world = R·v + t, so the network frame is centred at the
    posed local bounding-box centre as CGrasp does it; without it the world bounding box is used. ``seed`` fixes the
    latents. ``network``: ``cgrasp`` (direction-conditioned) or ``cgrasp_baseline`` (the same architecture trained
    without the direction; its condition is zero). ``receptacle_sdf`` (torch world points → signed distance) adds a
    receptacle-penetration term to the polish. ``with_metrics`` adds the DESIGN §7 per-grasp metrics;
    ``depth_along_approach`` adds their slow penetration depth along the approach (else None).
    Raises :class:`~service.core.errors.ModelUnavailable` when a
    checkpoint is missing and ``ValueError`` for bad arguments.
    """
    if hand not in ("right", "left"):
        raise ValueError("hand must be 'right' or 'left'")
    if network not in NETWORKS:
        raise ValueError(f"network must be one of {NETWORKS}")
    a = np.asarray(approach_directions, dtype=np.float64).reshape(-1, 3)
    norms = np.linalg.norm(a, axis=1, keepdims=True)
    if len(a) == 0 or not np.isfinite(a).all() or np.any(norms < 1e-9):
        raise ValueError("approach_directions must be finite, non-zero [N, 3] vectors")
    a = a / norms
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    net = bundle.network(network)
    rnet = bundle.network("refinenet") if refine else None
    from service.core.bundle import network_path

    provenance = network_path(network, bundle.model_dir, bundle.checkpoint_dir)[1]
    spec = hand_spec(bundle, provenance)
    obj, hit = prepare_object(bundle, object_mesh, object_pose)
    t1 = time.perf_counter()
    timing["prepare"] = (t1 - t0) * 1000.0
    timing["object_cache"] = 1.0 if hit else 0.0

    n = len(a)
    dtype = torch.float32
    bps_t = torch.as_tensor(obj.bps[hand], dtype=dtype)[None].expand(n, -1)
    a_net = torch.as_tensor(a, dtype=dtype)  # network-frame orientation = world orientation (mirrored for left)
    cond = direction_condition(a_net, hand) if CONDITIONED[network] else torch.zeros(n, 3, dtype=dtype)
    gen = torch.Generator().manual_seed(int(seed))  # (latents drawn on the CPU: the same on any device)
    dev = net.dec_bn1.weight.device
    # the decoder's products with this object's BPS (most of its weights), computed once per object
    terms = once_per(obj, f"decoder-terms:{provenance}:{network}:{hand}",
                       lambda: net.object_terms(torch.as_tensor(obj.bps[hand], dtype=dtype, device=dev)))
    out = net.sample(bps_t.to(dev), cond.to(dev), generator=gen, terms=terms)
    go, hp, tr = out["global_orient"].cpu(), out["hand_pose"].cpu(), out["transl"].cpu()
    t2 = time.perf_counter()
    timing["cgrasp"] = (t2 - t1) * 1000.0
    if rnet is not None:
        go, hp, tr = refine_grasps(rnet, spec, obj, hand, go, hp, tr)
    t3 = time.perf_counter()
    timing["refinenet"] = (t3 - t2) * 1000.0
    if polish:
        if CONDITIONED[network]:
            target = direction_condition(a_net, hand)
        else:
            with torch.no_grad():
                target = spec.palm_direction(spec.skinned(go, hp, tr))
        go, hp, tr = polish_grasps(spec, obj, hand, go, hp, tr, target, receptacle_sdf=receptacle_sdf,
                                         config=polish_config or PolishConfig())
    t4 = time.perf_counter()
    timing["polish"] = (t4 - t3) * 1000.0

    gw, hw, tw = to_world_mano(spec, obj, hand, go.double().numpy(), hp.double().numpy(), tr.double().numpy())
    with torch.no_grad():
        if hand == "right":  # the lean forward of MANO_RIGHT, in the network frame (world − origin)
            verts = spec.skinned(go, hp, tr).double().numpy() + obj.origin
        else:
            verts = _mano(spec.left, torch.as_tensor(gw, dtype=dtype), torch.as_tensor(hw, dtype=dtype),
                          torch.as_tensor(tw, dtype=dtype)).double().numpy()
    palm = spec.palm_direction(verts)
    err = metrics_mod.direction_error_deg(-a, palm)
    err = np.atleast_1d(np.asarray(err, dtype=np.float64))
    t5 = time.perf_counter()
    timing["mano"] = (t5 - t4) * 1000.0
    mets = grasp_metrics(obj, verts, a, with_depth=depth_along_approach) if with_metrics else [{} for _ in range(n)]
    timing["metrics"] = (time.perf_counter() - t5) * 1000.0
    body_model = spec.right_id if hand == "right" else spec.left_id
    mano = [{"global_orient": gw[i].tolist(), "hand_pose": hw[i].tolist(), "transl": tw[i].tolist(),
             "betas": [0.0] * 10, "side": hand, "body_model": body_model} for i in range(n)]
    timing["total"] = (time.perf_counter() - t0) * 1000.0
    return GraspSet(side=hand, mano=mano, vertices=verts, faces=spec.faces[hand], approach_direction=a,
                    palm_direction=palm, direction_error_deg=err, metrics=mets, sdf=obj.sdf_report, network=network,
                    refined=rnet is not None, polished=polish,
                    models={"network": f"{provenance}-{network.replace('_', '-')}",
                            "refinenet": f"{provenance}-refinenet" if rnet is not None else None,
                            "hand": body_model}, timing_ms=timing)
