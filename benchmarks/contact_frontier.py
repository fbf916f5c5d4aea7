"""How much contact the shipped (stand-in) MANO hand can make at a given depth: the training grasps wrapped onto their
own objects by a long gradient optimisation, measured exactly (docs/decisions/grasp-contact-ceilings.md).

Each grasp of a shard of ``datasets/grasps_v2`` is turned into its object's frame and optimised there for
``--iterations`` Adam steps, in the synthesiser's 20 finger parameters with its root and translation: every palmar
vertex within 2 cm of the surface pulled onto it (weight ``--attraction``, one row each), penetration past 1 mm
pushed out, the fingers kept apart and near their start. Each row prints the exact DESIGN §7 figures of the results
(contact ratio, penetration %, max depth over the vertices), and the oracle row picks, per grasp, the most contact
among the rows (and the grasp as synthesised) whose deepest vertex stays within the depth limit. The first line is
the bound of a rigid flat hand: the most vertices of the rest hand within 1 mm of any plane with none deeper than the
limit.

    GRASP_TORCH_THREADS=1 python benchmarks/contact_frontier.py --shard 20 --attraction 2 5 10 20 40 \\
        --json-out benchmarks/contact_frontier.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from service.core import metrics
from service.core.geometry.sdf import MeshSDF
from service.core.paths import REPO_ROOT
from service.training.synth.grasps.frames import in_object_frame
from service.training.synth.grasps.hand_kit import HandKit
from service.training.synth.grasps.object_fields import SDFGrid
from service.training.synth.grasps.shards import shard_objects
from service.training.synth.grasps.synthesizer import _self_collision

DATASET = REPO_ROOT / "datasets" / "grasps_v2"
PEN_MARGIN_M = 0.001  # penetration is pushed back from here (the metrics' threshold)
ATTRACT_RADIUS_M = 0.02
ATTRACT_TARGET_M = -0.0003


def flat_hand_bound(kit: HandKit, depth_limit_mm: float, directions: int = 20000) -> float:
    """The most contact of the rest hand against any plane that leaves no vertex deeper than the limit."""
    d = np.random.default_rng(0).normal(size=(directions, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h = kit.rest_vertices @ d.T
    return float((h >= h.max(0) - (depth_limit_mm + 1.0) * 1e-3).mean(0).max())


def wrap(kit: HandKit, grid: SDFGrid, go: torch.Tensor, tr: torch.Tensor, params: torch.Tensor, attraction: float,
         iterations: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The optimisation of the module docstring → (go, tr, params)."""
    inner = torch.as_tensor(np.nonzero(kit.inner)[0])
    start = params.clone()
    go, tr, params = (x.clone().requires_grad_(True) for x in (go, tr, params))
    opt = torch.optim.Adam([{"params": [go], "lr": 0.01}, {"params": [tr], "lr": 0.0015},
                            {"params": [params], "lr": 0.03}])
    for _ in range(iterations):
        opt.zero_grad()
        v, j = kit.forward(go, tr, params)
        sd = grid(v)
        pen = torch.relu(-PEN_MARGIN_M - sd)
        si = sd[:, inner]
        near = (si < ATTRACT_RADIUS_M) & (si > ATTRACT_TARGET_M)
        loss = (3e4 * (pen ** 2).sum(1) + 30.0 * pen.amax(1) + attraction * ((si - ATTRACT_TARGET_M) * near).sum(1)
                + 3e3 * _self_collision(j, v, kit.tip_ids) + 0.05 * ((params - start) ** 2).sum(1))
        loss.sum().backward()
        opt.step()
        with torch.no_grad():
            params.copy_(kit.fingers.clamp(params))
    return go.detach(), tr.detach(), params.detach()


def figures(exact: MeshSDF, vertices: np.ndarray) -> tuple[float, float, float]:
    """Contact ratio, penetration % and max depth (mm) of one hand [V, 3] by the exact signed distance."""
    sd = exact.signed_distance(vertices)
    return metrics.contact_ratio(sd), metrics.penetration_percentage(sd), metrics.max_penetration_depth_mm(sd)


def shard_figures(kit: HandKit, shard: int, attraction: list[float], iterations: int, objects: int | None
                  ) -> tuple[list[str], np.ndarray, list[tuple]]:
    """Per grasp: its family and [rows, 3] figures (row 0: as synthesised, then one per attraction weight); per
    object, its mesh, its first grasp's approach direction and that grasp's hand vertices in every row."""
    to_params = np.linalg.pinv(kit.fingers.matrix.double().numpy())  # the finger map is linear and injective
    families, rows, firsts = [], [], []
    for entry, mesh, sel, g in tqdm(shard_objects(DATASET, shard, objects=objects), desc=f"shard {shard}"):
        exact = MeshSDF(mesh.vertices, mesh.faces)
        grid = SDFGrid(mesh, max_cells=90, exact=exact if mesh.is_watertight else None)
        go, tr, _ = (torch.tensor(a, dtype=torch.float32) for a in in_object_frame(g, sel, kit.rest_joints[0]))
        params = torch.tensor(g["hand_pose"][sel] @ to_params.T, dtype=torch.float32)
        hands = [(go, tr, params)] + [wrap(kit, grid, go, tr, params, w, iterations) for w in attraction]
        with torch.no_grad():
            posed = [kit.forward(a, b, c)[0].double().numpy() for a, b, c in hands]
        for n in range(len(sel)):
            families.append(entry["family"])
            rows.append([figures(exact, p[n]) for p in posed])
        firsts.append((mesh, g["object_rotation"][sel[0]].T @ g["approach_direction"][sel[0]], [p[0] for p in posed]))
    return families, np.array(rows), firsts


def render_sheet(kit: HandKit, firsts: list[tuple], path: str) -> None:
    """One row per object: its first grasp in every row of the table, two views each."""
    from service.core.render import PALETTE, MeshItem, encode_png, render_views, tile_grid
    from service.core.vectors import unit

    tiles = []
    for mesh, u, hands in firsts:
        side = unit(np.cross(u, [0.0, 0.0, 1.0]) if abs(u[2]) < 0.95 else np.cross(u, [1.0, 0.0, 0.0]))
        views = [unit(side + 0.35 * u), unit(np.cross(u, side) + 0.35 * u)]
        views = [(w[0], w[2], -w[1]) for w in views]  # render_views(up="z") takes y-up view vectors
        for v in hands:
            tiles.append(render_views([MeshItem(np.asarray(mesh.vertices), np.asarray(mesh.faces), PALETTE["object"]),
                                       MeshItem(v, kit.faces, PALETTE["hand"])], views=views, size=200, up="z"))
    Path(path).write_bytes(encode_png(tile_grid(tiles, len(firsts[0][2]))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shard", type=int, default=20)
    ap.add_argument("--attraction", type=float, nargs="+", default=[2.0, 5.0, 10.0, 20.0, 40.0])
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--objects", type=int, default=None, help="the shard's first N objects only")
    ap.add_argument("--json-out")
    ap.add_argument("--preview", help="a PNG: each object's first grasp in every row")
    args = ap.parse_args()
    torch.set_num_threads(1)
    kit = HandKit()
    t0 = time.perf_counter()
    for limit in (2.6, 3.0):
        print(f"rigid flat hand, deepest vertex ≤ {limit} mm: contact ≤ {flat_hand_bound(kit, limit):.3f}")
    families, x, firsts = shard_figures(kit, args.shard, args.attraction, args.iterations, args.objects)
    if args.preview:
        render_sheet(kit, firsts, args.preview)
    names = ["as synthesised"] + [f"attraction {w:g}" for w in args.attraction]
    out = {"shard": args.shard, "iterations": args.iterations, "grasps": len(x), "rows": {}, "oracle": {},
           "families": {}}
    print(f"| {len(x)} grasps of shard {args.shard} | contact | penetration % | max depth mm |\n|---|---|---|---|")
    for r, name in enumerate(names):
        m = x[:, r].mean(0)
        out["rows"][name] = {"contact": m[0], "penetration_pct": m[1], "max_depth_mm": m[2]}
        print(f"| {name} | {m[0]:.3f} | {m[1]:.2f} | {m[2]:.2f} |")
    for limit in (2.0, 2.6, 3.0, 4.0):
        best = np.where(x[:, :, 2] <= limit, x[:, :, 0], -1.0).max(1)
        best = np.where(best < 0, x[:, 0, 0], best)  # none within the limit: as synthesised
        out["oracle"][str(limit)] = float(best.mean())
        print(f"| oracle: per grasp the most contact with max depth ≤ {limit} mm | {best.mean():.3f} | | |")
    fam = np.array(families)
    for f in sorted(set(families)):
        out["families"][f] = {name: x[fam == f, r].mean(0).tolist() for r, name in enumerate(names)}
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
