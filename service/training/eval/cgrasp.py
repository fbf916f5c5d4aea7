"""``grasp-service eval cgrasp``: CGrasp's condition accuracy and grasp quality on held-out object families, side by
side with the non-controllable baseline, each with and without the test-time polish (paper §4, DESIGN §7/§8).

Requests. Objects: the first instances of the test split of the held-out families (mug, wine glass, pan), upright
at the origin. Palm directions: the centres of a spherical k-means (200 centres) of the palm directions of the
synthesised TRAIN grasps, expressed in their object's frame (the data's random yaw undone); the requested approach
direction is the negated centre (DESIGN §3). Every centre is asked for ``samples`` times per object, each with its
own latent; the same seeds serve every configuration, so "+ polish" polishes exactly the grasps of its row.

Figures (DESIGN §7): direction error (mean / median / p90, degrees); contact ratio; penetration % (vertices ≥ 1 mm
inside); penetration volume (1 mm voxels, cm³, on the first ``volume_per_object`` grasps of each object, since
voxelising is slow); penetration depth along the approach direction (the paper's text, mm: the whole hand until
nothing is inside, and the lenient reading, each vertex inside until it is out) and max depth (deepest vertex, mm:
ObMan's penetration depth, which the paper cites and whose scale its figures have); diversity (cm, DESIGN §7 /
paper): for each object, all its grasps aligned at the same wrist (MANO root joint) position and palm orientation —
the palm direction turned onto a common axis, the roll about it free — mean pairwise vertex distance, averaged over
objects. Beside it, labelled as such, the finger articulation alone (the whole root rotation undone) over the same
grasps and over the samples of one request, with its ceiling: the flat hand against the closed fist under that
alignment (about 4.7 cm for the stand-in hand), so no set of grasps can reach the paper's 6.7 cm there, which is why
the paper's figures must leave the roll free; inference time per grasp (network + RefineNet + polish, batches of
``batch``; metrics excluded).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import trimesh
from tqdm import tqdm

from service.core import metrics
from service.core import render as render_mod
from service.core.grasp.hand import HandSpec, hand_spec
from service.core.grasp.object import GraspObject, prepare_object
from service.core.grasp.pipeline import generate_grasps, grasp_metrics
from service.procedural.objects import DEFAULT_TEST_FAMILIES, generate, list_objects

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle
    from service.procedural.objects import ProceduralObject

CONFIGS = (("cgrasp", False), ("cgrasp", True), ("cgrasp_baseline", False), ("cgrasp_baseline", True))


def config_name(network: str, polish: bool) -> str:
    return ("CGrasp" if network == "cgrasp" else "baseline") + (" + polish" if polish else "")


def spherical_kmeans(x: np.ndarray, k: int, seed: int = 0, iters: int = 50) -> np.ndarray:
    """k unit centres of unit vectors [N, 3] (k-means++ start, cosine assignment, seeded)."""
    x = np.asarray(x, dtype=np.float64)
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    k = min(k, len(x))
    centres = [x[rng.integers(len(x))]]
    for _ in range(k - 1):
        d = 1.0 - np.max(x @ np.asarray(centres).T, axis=1)
        p = np.maximum(d, 0) ** 2
        centres.append(x[rng.choice(len(x), p=p / p.sum())] if p.sum() > 0 else x[rng.integers(len(x))])
    c = np.asarray(centres)
    for _ in range(iters):
        label = np.argmax(x @ c.T, axis=1)
        new = np.array([x[label == j].sum(0) if np.any(label == j) else c[j] for j in range(k)])
        new /= np.linalg.norm(new, axis=1, keepdims=True)
        if np.allclose(new, c):
            break
        c = new
    return c


def palm_direction_centres(grasp_dir: str | Path = "datasets/grasps", k: int = 200, seed: int = 0) -> np.ndarray:
    """k-means centres of the train split's palm directions in their objects' frames."""
    from service.training.synth.grasps import load_grasps

    g, _ = load_grasps(grasp_dir, "train")
    d = np.einsum("nji,nj->ni", g["object_rotation"], g["palm_direction"])  # Rᵀ·d: the object's frame
    return spherical_kmeans(d, k, seed)


def test_objects(per_family: int = 2, families: Sequence[str] = DEFAULT_TEST_FAMILIES,
                 pool: int | None = None) -> list[ProceduralObject]:
    """The first ``per_family`` test instances of each of ``families`` (the held-out ones by default), among the
    first ``pool`` listed per family (default 4 × ``per_family``: every held-out instance is a test one)."""
    n = pool if pool is not None else max(per_family, 1) * 4
    specs = [s for s in list_objects(n, seed=0) if s.split == "test" and s.family in families]
    out = []
    for fam in families:
        out += [generate(s) for s in [s for s in specs if s.family == fam][:per_family]]
    return out


@dataclass
class ConfigResult:
    name: str
    direction_error: list[float] = field(default_factory=list)
    contact: list[float] = field(default_factory=list)
    penetration_pct: list[float] = field(default_factory=list)
    depth_mm: list[float] = field(default_factory=list)
    exit_depth_mm: list[float] = field(default_factory=list)
    max_depth_mm: list[float] = field(default_factory=list)
    volume_cm3: list[float] = field(default_factory=list)
    diversity_cm: list[float] = field(default_factory=list)
    diversity_articulation_cm: list[float] = field(default_factory=list)
    diversity_same_request_cm: list[float] = field(default_factory=list)
    seconds: float = 0.0
    n: int = 0
    per_family: dict = field(default_factory=dict)

    def summary(self) -> dict:
        def mean(x: list[float]) -> float:
            return float(np.mean(x)) if len(x) else float("nan")

        return {
            "direction_error_deg": metrics.summarize(self.direction_error),
            "contact_ratio": mean(self.contact),
            "penetration_pct": mean(self.penetration_pct),
            "penetration_volume_cm3": mean(self.volume_cm3),
            "volume_grasps": len(self.volume_cm3),
            "penetration_depth_mm": mean(self.depth_mm),
            "penetration_exit_depth_mm": mean(self.exit_depth_mm),
            "max_depth_mm": mean(self.max_depth_mm),
            "diversity_cm": mean(self.diversity_cm),
            "diversity_articulation_cm": mean(self.diversity_articulation_cm),
            "diversity_same_request_cm": mean(self.diversity_same_request_cm),
            "inference_ms_per_grasp": 1000.0 * self.seconds / max(self.n, 1),
            "grasps": self.n,
            "per_family": self.per_family,
        }


def wrist_and_rotation(spec: HandSpec, mano: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Posed root joint [N,3] and root rotation [N,3,3] of world-frame right/left MANO parameters."""
    from service.core.rotations import axis_angle_to_matrix

    go = np.array([m["global_orient"] for m in mano])
    tr = np.array([m["transl"] for m in mano])
    side = mano[0]["side"]
    return spec.j0[side] + tr, axis_angle_to_matrix(go)


def articulation_ceiling_cm(spec: HandSpec) -> float:
    """Pose diversity (cm) of the flat right hand and the closed fist with the root rotation undone: the widest the
    fingers alone can take two grasps apart, so a ceiling on any set's mean under that alignment."""
    from service.core.bodies.hand_poses import fist_pose

    with torch.no_grad():
        rest = spec.right(betas=torch.zeros(1, 10))
        fist = fist_pose(rest.joints[0, :16].double().numpy())
        poses = torch.tensor(np.stack([np.zeros(45), fist]), dtype=torch.float32)
        out = spec.right(betas=torch.zeros(2, 10), hand_pose=poses)
    return metrics.pose_diversity_cm(out.vertices.numpy(), out.joints[:, 0].numpy(), np.stack([np.eye(3)] * 2))


def run_eval(bundle: ModelBundle, *, per_family: int = 2, centres: int = 200, samples: int = 2, batch: int = 50,
             seed: int = 0, volume_per_object: int = 10, depth_per_object: int = 25, diversity_grasps: int = 100,
             configs: Sequence[tuple[str, bool]] = CONFIGS, grasp_dir: str | Path = "datasets/grasps",
             heatmap: str | Path | None = None, preview: str | Path | None = None, progress: bool = True) -> dict:
    """Run every configuration on every (object, centre, sample); returns the JSON-ready report."""
    t_start = time.perf_counter()
    dirs = -palm_direction_centres(grasp_dir, centres, seed)  # approach = −palm direction
    objects = test_objects(per_family)
    spec = hand_spec(bundle)
    results = {config_name(n, p): ConfigResult(config_name(n, p)) for n, p in configs}
    contact_freq = np.zeros(spec.n_vertices)
    contact_count = 0
    previews: list = []
    total = len(objects) * samples * len(configs) * int(np.ceil(len(dirs) / batch))
    bar = tqdm(total=total, desc="eval cgrasp", disable=not progress)
    for oi, obj in enumerate(objects):
        mesh = obj.mesh
        fam = obj.spec.family
        prepared, _ = prepare_object(bundle, mesh)
        for network, polish in configs:
            res = results[config_name(network, polish)]
            verts_all, mano_all, req_all, palm_all = [], [], [], []
            for s in range(samples):
                for start in range(0, len(dirs), batch):
                    a = dirs[start:start + batch]
                    gseed = seed + 100_000 * oi + 1000 * s + start
                    t0 = time.perf_counter()
                    gs = generate_grasps(bundle, mesh, a, "right", seed=gseed, polish=polish,
                                                  network=network, with_metrics=False)
                    res.seconds += time.perf_counter() - t0
                    res.n += len(a)
                    met = grasp_metrics(prepared, gs.vertices, a, with_depth=False)
                    res.direction_error += gs.direction_error_deg.tolist()
                    res.contact += [m["contact_ratio"] for m in met]
                    res.penetration_pct += [m["penetration_pct"] for m in met]
                    res.max_depth_mm += [m["max_depth_mm"] for m in met]
                    fam_r = res.per_family.setdefault(fam, {"direction_error_deg": [], "contact_ratio": [],
                                                            "penetration_pct": [], "max_depth_mm": []})
                    fam_r["direction_error_deg"] += gs.direction_error_deg.tolist()
                    fam_r["contact_ratio"] += [m["contact_ratio"] for m in met]
                    fam_r["penetration_pct"] += [m["penetration_pct"] for m in met]
                    fam_r["max_depth_mm"] += [m["max_depth_mm"] for m in met]
                    verts_all.append(gs.vertices)
                    mano_all += gs.mano
                    palm_all.append(gs.palm_direction)
                    req_all += list(range(start, start + len(a)))
                    if network == "cgrasp" and polish:
                        sd = prepared.signed_distance(gs.vertices.reshape(-1, 3)).reshape(len(a), -1)
                        contact_freq += (sd <= metrics.CONTACT_THRESHOLD_M).sum(0)
                        contact_count += len(a)
                        if s == 0 and start == 0:
                            previews += [(mesh, gs.vertices[i], gs.faces) for i in range(min(2, len(a)))]
                    bar.update(1)
            verts = np.concatenate(verts_all)
            req_dirs = dirs[np.asarray(req_all)]
            for i in range(min(depth_per_object, len(verts))):  # sphere tracing is slow: a subset
                res.depth_mm.append(metrics.penetration_depth_mm(verts[i], req_dirs[i], prepared))
                res.exit_depth_mm.append(metrics.penetration_exit_depth_mm(verts[i], req_dirs[i], prepared))
            for i in range(min(volume_per_object, len(verts))):
                res.volume_cm3.append(penetration_volume_cm3(prepared, verts[i], spec.faces["right"]))
            wrist, rot = wrist_and_rotation(spec, mano_all)
            pick = np.random.default_rng(seed + oi).permutation(len(verts))[:diversity_grasps]
            palm_frames = metrics.palm_direction_frames(np.concatenate(palm_all)[pick])
            res.diversity_cm.append(metrics.pose_diversity_cm(verts[pick], wrist[pick], palm_frames))
            res.diversity_articulation_cm.append(metrics.pose_diversity_cm(verts[pick], wrist[pick], rot[pick]))
            req = np.asarray(req_all)
            same = [metrics.pose_diversity_cm(verts[req == r], wrist[req == r], rot[req == r])
                    for r in np.unique(req) if (req == r).sum() > 1]
            if same:
                res.diversity_same_request_cm.append(float(np.mean(same)))
    bar.close()
    for res in results.values():
        for fam, d in res.per_family.items():
            res.per_family[fam] = {k: float(np.mean(v)) for k, v in d.items()}
    report = {
        "what": "CGrasp and the non-controllable baseline on held-out families, each with/without the polish",
        "objects": [o.spec.object_id for o in objects],
        "families": list(DEFAULT_TEST_FAMILIES),
        "centres": len(dirs), "samples_per_centre": samples, "batch": batch, "seed": seed,
        "hand": spec.right_id, "torch_threads": torch.get_num_threads(), "checkpoints": checkpoint_shas(bundle),
        "depth_grasps_per_object": depth_per_object, "volume_grasps_per_object": volume_per_object,
        "diversity_grasps_per_object": diversity_grasps,
        "diversity_alignment": "per object, all its grasps (a seeded random subset of diversity_grasps): "
                               "vertices minus the posed MANO root joint, then the palm direction turned onto a "
                               "common axis by the shortest arc (the roll about it free); mean pairwise per-vertex "
                               "distance; averaged over objects",
        "diversity_articulation_alignment": "finger articulation only: the same grasps with the whole root "
                                            "rotation undone (R^T) instead",
        "diversity_same_request_alignment": "finger articulation only, among the samples of one (object, "
                                            "direction) request",
        "articulation_ceiling_cm": articulation_ceiling_cm(spec),
        "articulation_ceiling": "the flat hand against the closed fist, root rotation undone: no two grasps of "
                                "this hand are that far apart under that alignment, so neither is any mean",
        "configs": {name: r.summary() for name, r in results.items()},
        "wall_s": time.perf_counter() - t_start,
    }
    if heatmap is not None and contact_count:
        write_contact_heatmap(bundle, contact_freq / contact_count, heatmap)
        report["contact_heatmap"] = str(heatmap)
    if preview is not None and previews:
        write_preview(previews, preview)
        report["preview"] = str(preview)
    return report


def penetration_volume_cm3(obj: GraspObject, vertices: np.ndarray, hand_faces: np.ndarray,
                           pitch: float = metrics.VOXEL_PITCH_M, margin: float = 0.003) -> float:
    """DESIGN §7 penetration volume (1 mm voxels on the world grid, a voxel counts when its centre is inside both),
    evaluated where the two can overlap: the box around the hand vertices within 2 mm of the object, plus a
    margin. Inside tests: the object's (ray parity / winding) and ray parity on the closed (watertight) hand."""
    sd = obj.signed_distance(vertices)
    near = vertices[sd < 0.002]
    if not len(near):
        return 0.0
    lo = np.floor((near.min(0) - margin) / pitch).astype(np.int64)
    hi = np.ceil((near.max(0) + margin) / pitch).astype(np.int64)
    axes = [(np.arange(lo[k], hi[k]) + 0.5) * pitch for k in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    in_obj = obj.sdf.contains(pts)
    if not in_obj.any():
        return 0.0
    hand = trimesh.Trimesh(vertices, hand_faces, process=False)
    shared = hand.ray.contains_points(pts[in_obj])
    return float(shared.sum() * pitch ** 3 * 1e6)


def checkpoint_shas(bundle: ModelBundle) -> dict:
    """sha256 of the network files the eval ran, so a model card can tell whether the figures are its own."""
    from service.core.bundle import network_path, public_path
    from service.core.checksums import sha256_file

    out = {}
    for name in ("cgrasp", "cgrasp_baseline", "refinenet"):
        path, provenance = network_path(name, bundle.model_dir, bundle.checkpoint_dir)
        out[name] = {"path": public_path(path, bundle.model_dir), "provenance": provenance,
                     "sha256": sha256_file(path) if path.is_file() else None}
    return out


def _colormap(x: np.ndarray) -> np.ndarray:
    """Blue (0) → yellow → red (1)."""
    x = np.clip(x, 0.0, 1.0)[:, None]
    lo, mid, hi = np.array([0.25, 0.35, 0.8]), np.array([0.95, 0.85, 0.3]), np.array([0.85, 0.1, 0.1])
    return np.where(x < 0.5, lo + (mid - lo) * (x / 0.5), mid + (hi - mid) * ((x - 0.5) / 0.5))


def write_contact_heatmap(bundle: ModelBundle, frequency: np.ndarray, path: str | Path, bins: int = 12) -> None:
    """Per-vertex contact frequency painted on the flat right hand (palm and back views); red = most often."""
    spec = hand_spec(bundle)
    with torch.no_grad():
        rest = spec.right(betas=torch.zeros(1, 10)).vertices[0].double().numpy()
    faces = spec.faces["right"]
    scale = frequency / max(float(frequency.max()), 1e-12)
    face_val = scale[faces].mean(1)
    level = np.minimum((face_val * bins).astype(int), bins - 1)
    items = [render_mod.MeshItem(rest, faces[level == b], tuple(_colormap(np.array([(b + 0.5) / bins]))[0]))
             for b in range(bins) if np.any(level == b)]
    # the stand-in's palm faces −y at rest, which is the "front" view of a z-up frame: palm, then back
    img = render_mod.render_views(items, views=("front", "back"), up="z", size=360)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(render_mod.encode_png(img))


def write_preview(items: list, path: str | Path, size: int = 180) -> None:
    """Grid of grasps: one row per grasp (object + hand), three views each."""
    rows = []
    for mesh, v, f in items:
        rows.append(render_mod.render_views(render_mod.scene_items(object=mesh, hands=[(v, f)]), up="z", size=size,
                                            views=("front", "left", "front_right")))
    grid = render_mod.tile_grid(rows, 2)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(render_mod.encode_png(grid))


def format_tables(report: dict) -> str:
    """The condition-accuracy and quality tables, configurations side by side."""
    names = list(report["configs"])
    cfg = report["configs"]
    head = "| metric | " + " | ".join(names) + " |"
    sep = "|---|" + "---|" * len(names)

    def row(label, fn):
        return f"| {label} | " + " | ".join(fn(cfg[n]) for n in names) + " |"

    lines = ["Condition accuracy (palm direction vs requested, degrees)", head, sep,
             row("mean / median / p90", lambda c: "{:.2f} / {:.2f} / {:.2f}".format(
                 c["direction_error_deg"]["mean"], c["direction_error_deg"]["median"],
                 c["direction_error_deg"]["p90"])), "",
             "Quality", head, sep,
             row("contact ratio", lambda c: f"{c['contact_ratio']:.3f}"),
             row("penetration %", lambda c: f"{c['penetration_pct']:.2f}"),
             row("penetration volume cm³", lambda c: f"{c['penetration_volume_cm3']:.2f} (n={c['volume_grasps']})"),
             row("penetration depth mm (along approach)", lambda c: f"{c['penetration_depth_mm']:.2f}"),
             row("  the same, inside vertices only", lambda c: f"{c['penetration_exit_depth_mm']:.2f}"),
             row("max depth mm (deepest vertex)", lambda c: f"{c['max_depth_mm']:.2f}"),
             row("diversity cm (wrist + palm direction aligned)", lambda c: f"{c['diversity_cm']:.2f}"),
             row("finger articulation cm (root rotation undone; ceiling {:.2f})".format(
                 report["articulation_ceiling_cm"]), lambda c: f"{c['diversity_articulation_cm']:.2f}"),
             row("finger articulation cm, one request", lambda c: f"{c['diversity_same_request_cm']:.2f}"),
             row("inference ms / grasp", lambda c: f"{c['inference_ms_per_grasp']:.1f}"),
             row("grasps", lambda c: str(c["grasps"]))]
    lines.append("")
    lines.append("Per family (contact / penetration % / max depth mm / direction error °)")
    fams = report["families"]
    lines.append("| family | " + " | ".join(names) + " |")
    lines.append(sep)
    for fam in fams:
        lines.append(f"| {fam} | " + " | ".join(
            "{:.3f} / {:.2f} / {:.2f} / {:.1f}".format(*(cfg[n]["per_family"].get(fam, {}).get(k, float("nan"))
                                                          for k in ("contact_ratio", "penetration_pct",
                                                                    "max_depth_mm", "direction_error_deg")))
            for n in names) + " |")
    return "\n".join(lines)


def save_report(report: dict, path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(report, indent=2) + "\n")
