"""``grasp-service build-assets``: the free stand-in SMPL-X body and MANO hands, built from Anny.

Output (under ``out_dir``, by default ``models/bodies/standin``):
    smplx/SMPLX_{NEUTRAL,FEMALE,MALE}.npz   official SMPL-X v1.0-style files (10 shape + 10 expression directions)
    mano/MANO_{RIGHT,LEFT}.pkl              official MANO-style files, plain numpy (no chumpy)
    annotations.json                        hand correspondence, palm direction, gaze, feet, simplified body, ...
    model_card.json                         provenance, licences, command, seed, sha256 of every file, figures

Recipe, per gender set (NEUTRAL uses both genders):
 1. sample adults from Anny's calibrated phenotype distribution (fixed seed), pose each into the SMPL-X T-pose with
    Anny's own skinning, read the SMPL-X joints off Anny's bone heads (see ``anny_source``);
 2. make every sample exactly left/right symmetric (average with its mirror image; Anny's face differs from its
    mirror by at most 0.4 mm), so the left hand is exactly the mirror of the right;
 3. PCA of the vertices: v_template = the mean, shapedirs = the first 10 components scaled by their standard
    deviation, so β ~ N(0, I) spans the sampled adult population; β₁'s sign is chosen so +β₁ is taller;
 4. J_regressor: per joint, non-negative weights summing to one over nearby vertices, fitted by least squares to
    the Anny joints of all samples, so the regressed joints follow the shape;
 5. skinning weights from Anny's bones summed per SMPL-X joint (``anny_source.joint_groups``).
The hands are cut from the NEUTRAL body (and the gendered files use the same vertex ids). Pose correctives and
expression directions are zero.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.assets.annotations import MANO_JOINT_SLOTS, build_annotations, face_landmarks, hand_cut
from service.assets.formats import write_npz, write_pkl
from service.assets.shape_space import NUM_BETAS, fit_joint_regressor, joint_candidates, shape_space
from service.assets.symmetry import MIRROR, mirror_map, symmetrise_joints, symmetrise_vertices
from service.assets.topology import components
from service.core.bodies.joints import (
    MANO_PARENTS,
    NUM_SMPLX_JOINTS,
    RIGHT_WRIST,
    SMPLX_PARENTS,
    smplx_mirror_permutation,
)
from service.core.checksums import sha256_file
from service.core.paths import STANDIN_DIR

GENDERS = ("neutral", "female", "male")
NUM_EXPRESSION = 10
# Where the mean body's pelvis joint is put (SMPL-X frame). The licensed SMPL-X templates have their pelvis near
# here (about 0.35 m below the origin), so translations transfer roughly between the two.
PELVIS_REST = np.array([0.0, -0.35, 0.0])


@dataclass
class BuildConfig:
    out_dir: Path
    seed: int = 20250301
    samples: int = 300
    previews: bool = True


@dataclass
class BodySet:
    gender: str
    v_template: np.ndarray  # [V,3]
    shapedirs: np.ndarray  # [V,3,10]
    std: np.ndarray  # [10] metres-norm of each component before scaling (for the card)
    explained: np.ndarray  # [10] fraction of variance
    j_regressor: np.ndarray  # [55,V]
    joint_rms_m: float
    heights: dict


def _kintree(parents) -> np.ndarray:
    p = np.array(parents, dtype=np.int64)
    p[0] = -1
    return np.stack([p, np.arange(len(p), dtype=np.int64)])


def _stature(v: np.ndarray) -> float:
    return float(v[:, 1].max() - v[:, 1].min())


def build(cfg: BuildConfig, log: Callable[..., None] = print) -> dict:
    """Build every stand-in file under ``cfg.out_dir``; returns the model card (also written)."""
    from service.assets import anny_source as A

    t0 = time.time()
    model = A.load_anny()
    log(f"anny {A.anny_version()} loaded in {time.time() - t0:.0f} s")
    faces = A.faces(model)
    n_vert = int(model.template_vertices.shape[0])
    template_anny = model.template_vertices.detach().numpy()
    mirror, mirror_ok = mirror_map(template_anny * np.array([1.0, 1.0, 1.0]))
    comp = components(n_vert, faces)
    main = comp == np.bincount(comp).argmax()
    weights_raw = A.smplx_weights(model)
    perm = smplx_mirror_permutation()
    weights = weights_raw.copy()
    weights[mirror_ok] = 0.5 * (weights_raw[mirror_ok] + weights_raw[mirror[mirror_ok]][:, perm])
    labels = list(model.bone_labels)
    bw = model.vertex_bone_weights.detach().numpy()
    bi = model.vertex_bone_indices.detach().numpy()
    toe_weights = {}
    for name in ("toe1-2.L", "toe5-3.L", "toe1-2.R", "toe5-3.R"):
        toe_weights[name] = (bw * (bi == labels.index(name))).sum(1)

    # hands: the right hand is cut by a plane across the forearm just above the wrist joint; the left is its mirror
    rest = A.posed_batch(model, A.mean_phenotype(model, "neutral"))
    hand_right = hand_cut(rest["vertices"][0], faces, rest["joints"][0], main & mirror_ok)
    hand_left = mirror[hand_right]
    # hand vertices move with the hand only: forearm weight folds into the wrist (exact MANO <-> SMPL-X match)
    for ids, wrist, elbow in ((hand_right, RIGHT_WRIST, 19), (hand_left, 20, 18)):
        weights[ids, wrist] += weights[ids, elbow]
        weights[ids, elbow] = 0.0
    weights /= weights.sum(1, keepdims=True)
    eye_comp = {}
    for j in (23, 24):
        w_eye = weights[:, j]
        eye_comp[j] = int(np.bincount(comp[w_eye > 0.5]).argmax())

    sets: dict[str, BodySet] = {}
    hw = None
    for gi, gender in enumerate(GENDERS):
        t = time.time()
        ph = A.sample_adult_phenotypes(model, gender, cfg.samples, cfg.seed + gi)
        posed = A.posed_batch(model, ph)
        verts = symmetrise_vertices(posed["vertices"], mirror, mirror_ok)
        joints = symmetrise_joints(posed["joints"])
        mean_v, dirs, std, explained = shape_space(verts)
        mean_j = joints.mean(0)
        cands = joint_candidates(mean_v, mean_j, comp, eye_comp, hand_right, hand_left, mirror_ok)
        reg, rms = fit_joint_regressor(verts, joints, cands, mirror, mean_v, dirs)
        shift = PELVIS_REST - reg[0] @ mean_v
        v_template = mean_v + shift
        heights = {"beta0": _stature(v_template), "beta1_plus2": _stature(v_template + 2 * dirs[:, :, 0]),
                   "beta1_minus2": _stature(v_template - 2 * dirs[:, :, 0]),
                   "samples_p5_p95": [float(np.percentile([_stature(x) for x in verts], q)) for q in (5, 95)]}
        sets[gender] = BodySet(gender, v_template, dirs, std, explained, reg, rms, heights)
        log(f"{gender}: {cfg.samples} adults posed and fitted in {time.time() - t:.0f} s; joint RMS "
            f"{rms * 1000:.2f} mm; stature {heights['beta0']:.3f} m (beta1 = -2/+2: "
            f"{heights['beta1_minus2']:.3f}/{heights['beta1_plus2']:.3f})")
        if gender == "neutral":
            hw = (v_template, reg @ v_template)

    out = Path(cfg.out_dir)
    written: list[Path] = []
    v_neutral, j_neutral = hw
    landmarks = face_landmarks(v_neutral, faces, weights, j_neutral, main)
    zeros45 = np.zeros(45, np.float32)
    for gender, s in sets.items():
        shapedirs = np.concatenate([s.shapedirs, np.zeros((n_vert, 3, NUM_EXPRESSION))], axis=2)
        arrays = {
            "v_template": s.v_template.astype(np.float32),
            "f": faces.astype(np.int64),
            "shapedirs": shapedirs.astype(np.float32),
            "posedirs": np.zeros((n_vert, 3, (NUM_SMPLX_JOINTS - 1) * 9), np.float32),
            "J_regressor": s.j_regressor.astype(np.float32),
            "weights": weights.astype(np.float32),
            "kintree_table": _kintree(SMPLX_PARENTS),
            "hands_componentsl": np.eye(45, dtype=np.float32),
            "hands_componentsr": np.eye(45, dtype=np.float32),
            "hands_meanl": zeros45,
            "hands_meanr": zeros45,
            **landmarks,
        }
        path = out / "smplx" / f"SMPLX_{gender.upper()}.npz"
        write_npz(path, arrays)
        written.append(path)

    # MANO from the NEUTRAL body: the hand's vertices, its faces, its joints' weights and regressor rows
    s = sets["neutral"]
    inside = np.zeros(n_vert, bool)
    inside[hand_right] = True
    local = np.full(n_vert, -1)
    local[hand_right] = np.arange(len(hand_right))
    mano_faces = local[faces[inside[faces].all(1)]]
    j_rest = s.j_regressor @ s.v_template
    wrist_rest = j_rest[RIGHT_WRIST]
    slots = list(MANO_JOINT_SLOTS)
    mano_w = weights[hand_right][:, slots]
    if not np.allclose(mano_w.sum(1), 1.0, atol=1e-6):
        raise RuntimeError("hand vertices carry weight outside the hand")
    mano_reg = s.j_regressor[slots][:, hand_right]
    if not np.allclose(mano_reg.sum(1), 1.0, atol=1e-6):
        raise RuntimeError("hand joints regressed from vertices outside the hand")
    hands = {}
    for side in ("right", "left"):
        m = MIRROR if side == "left" else np.ones(3)
        f = mano_faces if side == "right" else mano_faces[:, [0, 2, 1]]
        hands[side] = {
            "v_template": ((s.v_template[hand_right] - wrist_rest) * m).astype(np.float32),
            "f": f.astype(np.int64),
            "shapedirs": (s.shapedirs[hand_right] * m[None, :, None]).astype(np.float32),
            "posedirs": np.zeros((len(hand_right), 3, 15 * 9), np.float32),
            "J_regressor": mano_reg.astype(np.float32),
            "weights": mano_w.astype(np.float32),
            "kintree_table": _kintree(MANO_PARENTS),
            "hands_components": np.eye(45, dtype=np.float32),
            "hands_mean": zeros45,
            "bs_style": "lbs",
            "bs_type": "lrotmin",
        }
        path = out / "mano" / f"MANO_{side.upper()}.pkl"
        write_pkl(path, hands[side])
        written.append(path)

    ann = build_annotations(s.v_template, faces, weights, j_rest, comp, eye_comp, hand_right, hand_left,
                            mano_faces, toe_weights)
    ann["mano"]["wrist_offset"] = [float(x) for x in wrist_rest.astype(np.float32)]
    ann["notes"]["wrist_offset"] = ("MANO_RIGHT vertex i = SMPLX_NEUTRAL vertex right_hand_vertices[i] - wrist_offset "
                                    "at beta = 0 (the right wrist joint is the MANO origin)")
    ann_path = out / "annotations.json"
    ann_path.write_text(json.dumps(ann, indent=1, sort_keys=True) + "\n")
    written.append(ann_path)

    card = {
        "name": "standin-anny",
        "what": "Free stand-in SMPL-X body (neutral/female/male) and MANO hands in the official file formats, "
                "built from the Anny parametric body model.",
        "provenance": "standin",
        "licence": {
            "these files": "Apache-2.0 (derived from Anny; see below)",
            "anny code": "Apache-2.0 (NAVER Corp.)",
            "anny / MakeHuman assets": "CC0-1.0",
        },
        "source": {"package": "anny", "version": A.anny_version(),
                   "topology": "default (as quads, split by service.assets.anny_source.split_quads)", "rig": "default"},
        "command": "grasp-service build-assets" + ("" if out == STANDIN_DIR else f" --out {out}")
                   + ("" if cfg.seed == BuildConfig.seed else f" --seed {cfg.seed}")
                   + ("" if cfg.samples == BuildConfig.samples else f" --samples {cfg.samples}"),
        "seed": cfg.seed,
        "samples_per_gender": cfg.samples,
        "counts": {"smplx_vertices": n_vert, "smplx_faces": len(faces), "smplx_joints": NUM_SMPLX_JOINTS,
                   "mano_vertices": len(hand_right), "mano_faces": len(mano_faces), "mano_joints": 16,
                   "betas": NUM_BETAS, "expression": NUM_EXPRESSION},
        "decisions": {
            "pose_correctives": "zero (posedirs are all zeros)",
            "expression": "10 zero directions (the SMPL-X v1.0 layout: 10 shape + 10 expression)",
            "betas": "PCA of adult Anny phenotypes (age 18-80); each direction scaled by its standard deviation",
            "hand_pca": "identity components, zero mean (use use_pca=False, flat_hand_mean=True)",
            "landmarks": "placeholder face triangles; not the licensed model's landmark convention",
            "jaw": "no Anny bone: placed in the head, no skinning weight",
        },
        "figures": {
            g: {"joint_regressor_rms_mm": round(b.joint_rms_m * 1000, 3),
                "stature_m": {k: (round(x, 4) if isinstance(x, float) else [round(y, 4) for y in x])
                              for k, x in b.heights.items()},
                "pca_explained_variance": [round(float(x), 5) for x in b.explained],
                "pca_std": [round(float(x), 5) for x in b.std]}
            for g, b in sets.items()
        },
        "files": {str(p.relative_to(out)): sha256_file(p) for p in written},
    }
    if cfg.previews:
        from service.assets.previews import render_previews

        card["previews"] = [str(p.relative_to(out)) for p in render_previews(out / "previews", standin_dir=out)]
    (out / "model_card.json").write_text(json.dumps(card, indent=1) + "\n")
    log(f"wrote {len(written)} files and model_card.json to {out} in {time.time() - t0:.0f} s")
    return card
