"""``grasp-service build-reach-envelope``: the reach envelope (:mod:`service.core.standing.envelope`) from the reach
data set — a seeded subset of its balanced right-arm training reaches whose arm points straight back to the body
(as CReach is asked for them), each posed with the stand-in SMPL-X of its gender and reduced to where it stands."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from service.core.bodies.joints import ARM_CHAIN, RIGHT_HAND_JOINTS
from service.core.checksums import sha256_file
from service.core.paths import REPO_ROOT
from service.core.standing.envelope import SLAB, SLABS, ReachEnvelope, lateral_bin, save_envelope

FIELDS = ("fullpose", "transl", "wrist", "height", "direction", "betas", "gender", "grasp_type", "com_margin")
STRAIGHT_DEG = 10.0  # records whose arm's floor direction lies this close to straight back to the body
BATCH = 500


def shown(path: Path) -> str:
    """A path as a model card records it: relative to the repository where it lies inside it."""
    p = Path(path).resolve()
    return p.relative_to(REPO_ROOT).as_posix() if p.is_relative_to(REPO_ROOT) else p.as_posix()


def load_reaches(data_dir: Path, split: str = "train") -> dict[str, np.ndarray]:
    """The fields of one split of the reach data set, concatenated over its files."""
    files = sorted((data_dir / split).glob(f"{split}_*.npz"))
    if not files:
        raise FileNotFoundError(f"no {split}_*.npz under {data_dir / split}")
    parts = [np.load(f) for f in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in FIELDS}


def straight_right_reaches(data: dict[str, np.ndarray], balanced_m: float = 0.0) -> np.ndarray:
    """Indices of the right-arm records whose arm points within ``STRAIGHT_DEG`` of straight back (−z, the body
    facing +z) and whose centre of mass lies at least ``balanced_m`` inside the base of support."""
    d = data["direction"]
    azimuth = np.degrees(np.arctan2(-d[:, 0], -d[:, 2]))
    return np.flatnonzero((data["grasp_type"] == 0) & (np.abs(azimuth) < STRAIGHT_DEG)
                          & (data["com_margin"] >= balanced_m))


def reduce_bodies(vertices: np.ndarray, joints: np.ndarray, rest_height: np.ndarray, direction: np.ndarray,
                  keep: np.ndarray) -> dict[str, np.ndarray]:
    """Envelope rows of posed canonical bodies (y-up, floor y = 0; vertices [B, V, 3], joints [B, J, 3]) of rest
    heights [B] reaching with the right wrist along ``direction`` [B, 3]; ``keep`` [V] marks the vertices that are
    not the reaching arm's."""
    wrist = joints[:, ARM_CHAIN["right"][3]]
    u = direction[:, [0, 2]] / np.linalg.norm(direction[:, [0, 2]], axis=1, keepdims=True)
    rel = vertices[:, keep][..., [0, 2]] - wrist[:, None, [0, 2]]
    scale = rest_height[:, None]
    along = (rel * u[:, None]).sum(-1) / scale
    lat = (rel[..., 0] * u[:, None, 1] - rel[..., 1] * u[:, None, 0]) / scale  # along z × u, in world terms
    slab = np.floor(vertices[:, keep, 1] / scale / SLAB).astype(np.int64)
    cell = np.where((slab >= 0) & (slab < SLABS), slab * 3 + lateral_bin(lat), -1)
    near = np.full((len(vertices), SLABS * 3), np.inf)
    far = np.full((len(vertices), SLABS * 3), -np.inf)
    for b in range(len(vertices)):
        ok = cell[b] >= 0
        np.minimum.at(near[b], cell[b][ok], along[b][ok])
        np.maximum.at(far[b], cell[b][ok], along[b][ok])
    near[~np.isfinite(near)] = np.nan
    far[~np.isfinite(far)] = np.nan
    neck = joints[:, 12] - joints[:, 0]
    lean = np.degrees(np.arccos(np.clip(neck[:, 1] / np.linalg.norm(neck, axis=1), -1.0, 1.0)))
    return {"height": wrist[:, 1] / rest_height, "near": near.reshape(-1, SLABS, 3),
            "far": far.reshape(-1, SLABS, 3), "lean_deg": lean, "body_height_m": rest_height,
            "elevation_deg": np.degrees(np.arcsin(np.clip(direction[:, 1], -1.0, 1.0)))}


def build_envelope(data_dir: Path, out: Path, *, records: int = 6000, seed: int = 0,
                   log: Callable[[str], None] = print) -> dict:
    """Write the envelope of ``records`` seeded reaches of ``data_dir`` to ``out`` and its model card beside it;
    returns the card."""
    from smplx.lbs import blend_shapes

    from service.core.bodies.registry import BodyModels

    torch.set_num_threads(1)
    data = load_reaches(data_dir)
    pool = straight_right_reaches(data)
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(pool, size=min(records, len(pool)), replace=False))
    bodies = BodyModels()
    rows: list[dict[str, np.ndarray]] = []
    for code, gender in enumerate(("female", "male")):
        body = bodies.get(f"standin-smplx-{gender}")
        arm = list(ARM_CHAIN["right"][1:]) + list(RIGHT_HAND_JOINTS)
        keep = ~np.isin(body.model.lbs_weights.detach().numpy().argmax(1), arm)
        ids = chosen[data["gender"][chosen] == code]
        for s in range(0, len(ids), BATCH):
            ii = ids[s:s + BATCH]
            fp = torch.as_tensor(data["fullpose"][ii], dtype=torch.float32)
            betas = torch.as_tensor(data["betas"][ii], dtype=torch.float32)
            with torch.no_grad():
                posed = body(betas=betas, global_orient=fp[:, :3], body_pose=fp[:, 3:66], jaw_pose=fp[:, 66:69],
                             leye_pose=fp[:, 69:72], reye_pose=fp[:, 72:75], left_hand_pose=fp[:, 75:120],
                             right_hand_pose=fp[:, 120:165],
                             transl=torch.as_tensor(data["transl"][ii], dtype=torch.float32))
                rest = (body.model.v_template + blend_shapes(betas, body.model.shapedirs))[..., 1]
            height = (rest.max(1).values - rest.min(1).values).double().numpy()
            rows.append(reduce_bodies(posed.vertices.double().numpy(), posed.joints.double().numpy(), height,
                                      data["direction"][ii].astype(np.float64), keep))
            log(f"{gender}: {min(s + BATCH, len(ids))}/{len(ids)}")
    cat = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    env = ReachEnvelope(**cat)
    save_envelope(out, env)
    manifest = data_dir / "manifest.json"
    card = {
        "name": "reach-envelope",
        "what": "Where balanced bodies of the reach data set stand when their right wrist reaches a target: per "
                "record the wrist height and arm elevation, and per height slab x lateral bin the nearest and "
                "farthest body part (other than the reaching arm) along the arm's floor direction, all in units of "
                "the body's height (service/core/standing/envelope.py).",
        "file": out.name,
        "how_made": {"command": f"grasp-service build-reach-envelope --data {shown(data_dir)} --out {shown(out)} "
                                f"--records {records} --seed {seed}",
                     "function": "service.training.reach_envelope.build_envelope", "seed": seed,
                     "data": f"{shown(data_dir)} train split, right arm, arm within {STRAIGHT_DEG:g} deg of "
                             "straight back, centre of mass inside the base of support",
                     "data_manifest_sha256": sha256_file(manifest) if manifest.is_file() else None,
                     "body_model": "standin-smplx (female, male)"},
        "records": len(env), "pool": len(pool),
        "stats": {"body_height_m": [float(env.body_height_m.min()), float(env.body_height_m.max())],
                  "wrist_height_over_body_height": [float(env.height.min()), float(env.height.max())],
                  "elevation_deg": [float(env.elevation_deg.min()), float(env.elevation_deg.max())],
                  "trunk_lean_deg_median": float(np.median(env.lean_deg))},
        "licence": "Apache-2.0 (generated by this project from its own synthetic data)",
        "sha256": sha256_file(out),
    }
    out.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    log(f"wrote {out} ({len(env)} records, {out.stat().st_size / 1e6:.2f} MB)")
    return card

