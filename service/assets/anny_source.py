"""What the stand-in body takes from Anny: rest meshes of sampled adults posed into SMPL-X's canonical T-pose, the
bone heads that become SMPL-X joints, and the skinning weights regrouped onto SMPL-X joints.

Only this module imports ``anny`` (the ``assets`` extra). Anny's default topology and rig are used (DESIGN §11),
loaded as quads and split into triangles here (:func:`split_quads`); its SMPL/SMPL-X topologies need non-commercial
files and are never touched.

Frames: Anny's rest is z-up, facing −y, an A-pose; its ``.L`` side is at +x, which is SMPL-X's left. We pose the
rest into a T-pose in Anny's frame (arms along ±x, palms down, fingers straight in the palm plane) with Anny's own
skinning, then change axes (x, y, z) -> (x, z, −y) into SMPL-X's frame (y-up, facing +z).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from service.core.bodies.joints import NUM_SMPLX_JOINTS, SMPLX_JOINTS

if TYPE_CHECKING:
    from anny import Anny

# SMPL-X joint -> Anny bones whose skinning weights it takes. The joint sits at the head of the first bone listed
# (except the feet, see FOOT_JOINT_AT). Metacarpals fold into the wrist, toes into the foot, eyes into the eyes,
# everything else of the face (teeth, tongue: Anny's default rig has no jaw or face bones) into the head.
_SIDE_GROUPS = {
    "hip": ["upperleg01", "upperleg02"],
    "knee": ["lowerleg01", "lowerleg02"],
    "ankle": ["foot"],
    "foot": [f"toe{t}-{k}" for t in range(1, 6) for k in (1, 2, 3) if not (t == 1 and k == 3)],
    "collar": ["clavicle", "shoulder01"],
    "shoulder": ["upperarm01", "upperarm02"],
    "elbow": ["lowerarm01", "lowerarm02"],
    "wrist": ["wrist", "metacarpal1", "metacarpal2", "metacarpal3", "metacarpal4"],
    "eye_smplhf": ["eye"],
}
_ANNY_FINGER = {"thumb": 1, "index": 2, "middle": 3, "ring": 4, "pinky": 5}  # MakeHuman finger1 is the thumb
_MIDLINE_GROUPS = {
    "pelvis": ["root", "pelvis.L", "pelvis.R", "spine05", "spine04"],
    "spine1": ["spine03"],
    "spine2": ["spine02"],
    "spine3": ["spine01"],
    "neck": ["neck01", "neck02", "neck03"],
    "head": ["head"],
    "jaw": [],
}
FOOT_JOINT_AT = "mean of the heads of toe1-1 ... toe5-1 (the ball of the foot)"
# The jaw has no Anny bone: it is placed at a fixed offset from the head joint (SMPL-X frame, metres) and gets no
# skinning weight, so jaw rotations do nothing on the stand-in.
JAW_OFFSET_FROM_HEAD = np.array([0.0, -0.025, 0.035])
THUMB_LIFT = 0.5  # fraction of the rest thumb's drop below the palm plane that the T-pose removes


def joint_groups() -> dict[str, list[str]]:
    """SMPL-X joint name -> Anny bone labels (the first one gives the joint position)."""
    groups: dict[str, list[str]] = {}
    for name in SMPLX_JOINTS:
        if name in _MIDLINE_GROUPS:
            groups[name] = list(_MIDLINE_GROUPS[name])
            continue
        side, rest = name.split("_", 1)
        s = "L" if side == "left" else "R"
        if rest in _SIDE_GROUPS:
            groups[name] = [f"{b}.{s}" for b in _SIDE_GROUPS[rest]]
        else:  # finger joint, e.g. index2
            finger, k = rest[:-1], rest[-1]
            groups[name] = [f"finger{_ANNY_FINGER[finger]}-{k}.{s}"]
    return groups


def load_anny() -> Anny:
    """Anny's default full-body model in float64, its faces kept as quads (the first construction builds a cache,
    about a minute)."""
    import torch

    os.environ.setdefault("ANNY_CACHE_DIR", str(Path.home() / ".cache" / "anny"))
    import anny

    model = anny.Anny(topology="anny-quads")
    return model.to(dtype=torch.float64)


def anny_version() -> str:
    import anny

    return anny.__version__


def sample_adult_phenotypes(model: Anny, gender: str, n: int, seed: int) -> dict:
    """``n`` adult phenotypes (morphological age 18–80, Anny's WHO-calibrated height/weight/muscle/proportion
    distributions). ``gender``: "female" (Anny gender 1), "male" (0) or "neutral" (uniform in [0, 1])."""
    import torch
    from anny.shape_distribution import SimpleShapeDistribution

    torch.manual_seed(seed)
    dt = model.dtype
    lo, hi = {"female": (1.0, 1.0), "male": (0.0, 0.0), "neutral": (0.0, 1.0)}[gender]
    if lo == hi:
        gdist = torch.distributions.Uniform(torch.tensor(lo - 1e-9, dtype=dt), torch.tensor(hi, dtype=dt))
    else:
        gdist = torch.distributions.Uniform(torch.tensor(lo, dtype=dt), torch.tensor(hi, dtype=dt))
    adist = torch.distributions.Uniform(torch.tensor(18.0, dtype=dt), torch.tensor(80.0, dtype=dt))
    dist = SimpleShapeDistribution(model, morphological_age_distribution=adist, gender_distribution=gdist)
    _, pheno = dist.sample(n)
    if lo == hi:
        pheno["gender"] = torch.full((n,), lo, dtype=dt)
    return {k: v.detach().clone() for k, v in pheno.items()}


def mean_phenotype(model: Anny, gender: str) -> dict:
    import torch

    g = {"female": 1.0, "male": 0.0, "neutral": 0.5}[gender]
    return {k: torch.tensor([0.5 if k != "gender" else g], dtype=model.dtype) for k in model.phenotype_labels}


# --------------------------------------------------------------------------------------------------------------
# T-pose

def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    a, b = _unit(a), _unit(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -0.999999:  # opposite: any perpendicular axis
        axis = _unit(np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0]))
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _frame_rotation(f_src, s_src, f_dst, s_dst) -> np.ndarray:
    """The rotation taking f_src to f_dst exactly and s_src (made orthogonal to f) as close to s_dst as it can."""
    def basis(f, s):
        f = _unit(np.asarray(f, float))
        s = _unit(np.asarray(s, float) - (np.asarray(s, float) @ f) * f)
        return np.stack([f, s, np.cross(f, s)], axis=1)

    return basis(f_dst, s_dst) @ basis(f_src, s_src).T


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = _unit(np.asarray(axis, float))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def tpose_world_rotations(labels: list[str], heads: np.ndarray, rest_rot: np.ndarray) -> np.ndarray:
    """World rotations G [J,3,3] (Anny frame) that bring one rest skeleton into the T-pose.

    Arms: the upper arm takes the smallest rotation onto ±x; the elbow straightens; the hand frame (towards the
    middle-finger base, across towards the index) goes to (±x, −y), palm down, thumb forward; the forearm twist is
    shared between its two bones. Fingers 2–5 go straight, each along its proximal phalanx projected into the palm
    plane. The thumb turns with the hand and is lifted halfway towards the palm plane. Everything else keeps its rest
    orientation."""
    idx = {name: i for i, name in enumerate(labels)}
    G = np.tile(np.eye(3), (len(labels), 1, 1))
    y_axis = rest_rot[:, :, 1]  # Anny bones point along their local y axis
    for s, sign in (("L", 1.0), ("R", -1.0)):
        out = np.array([sign, 0.0, 0.0])
        u = _unit(heads[idx[f"lowerarm01.{s}"]] - heads[idx[f"upperarm01.{s}"]])
        g_upper = _min_rotation(u, out)
        a = g_upper @ _unit(heads[idx[f"wrist.{s}"]] - heads[idx[f"lowerarm01.{s}"]])
        g_fore = _min_rotation(a, out) @ g_upper
        f_hand = _unit(heads[idx[f"finger3-1.{s}"]] - heads[idx[f"wrist.{s}"]])
        s_hand = _unit(heads[idx[f"finger2-1.{s}"]] - heads[idx[f"finger5-1.{s}"]])
        g_hand = _frame_rotation(f_hand, s_hand, out, [0.0, -1.0, 0.0])
        # twist about the arm axis left between the straightened forearm and the hand
        s_f = g_fore @ s_hand
        s_f = s_f - (s_f @ out) * out
        s_h = g_hand @ s_hand
        s_h = s_h - (s_h @ out) * out
        twist = np.arctan2(np.cross(_unit(s_f), _unit(s_h)) @ out, _unit(s_f) @ _unit(s_h))
        for b in ("upperarm01", "upperarm02"):
            G[idx[f"{b}.{s}"]] = g_upper
        G[idx[f"lowerarm01.{s}"]] = _axis_rotation(out, twist / 3) @ g_fore
        G[idx[f"lowerarm02.{s}"]] = _axis_rotation(out, 2 * twist / 3) @ g_fore
        for b in ("wrist", "metacarpal1", "metacarpal2", "metacarpal3", "metacarpal4"):
            G[idx[f"{b}.{s}"]] = g_hand
        for finger in (2, 3, 4, 5):
            d1 = g_hand @ y_axis[idx[f"finger{finger}-1.{s}"]]
            target = _unit(d1 - np.array([0.0, 0.0, d1[2]]))
            for k in (1, 2, 3):
                b = idx[f"finger{finger}-{k}.{s}"]
                G[b] = _min_rotation(g_hand @ y_axis[b], target) @ g_hand
        # the thumb: rigidly lifted halfway towards the palm plane (Anny's rest thumb hangs well below the palm)
        t1 = g_hand @ y_axis[idx[f"finger1-1.{s}"]]
        lift = _min_rotation(t1, _unit(t1 - np.array([0.0, 0.0, THUMB_LIFT * t1[2]])))
        for k in (1, 2, 3):
            G[idx[f"finger1-{k}.{s}"]] = lift @ g_hand
    return G


def posed_batch(model: Anny, phenotypes: dict, batch: int = 64) -> dict[str, np.ndarray]:
    """T-posed meshes and SMPL-X joints for a batch of phenotypes, in SMPL-X's frame (y-up, facing +z).

    Returns ``vertices`` [N,V,3], ``joints`` [N,55,3] (before any re-centring)."""
    import torch

    labels = list(model.bone_labels)
    n = len(next(iter(phenotypes.values())))
    verts, joints = [], []
    groups = joint_groups()
    idx = {name: i for i, name in enumerate(labels)}
    for start in range(0, n, batch):
        ph = {k: v[start:start + batch] for k, v in phenotypes.items()}
        b = len(next(iter(ph.values())))
        coeffs = model._get_phenotype_blendshape_coefficients(
            *model.get_tensor_inputs(None, ph, None, None)[1:])
        rest = model.get_rest_model(coeffs)
        heads = rest["rest_bone_heads"].detach().numpy()
        rest_poses = rest["rest_bone_poses"].detach().numpy()
        deltas = np.tile(np.eye(4), (b, len(labels), 1, 1))
        for i in range(b):
            G = tpose_world_rotations(labels, heads[i], rest_poses[i, :, :3, :3])
            deltas[i, :, :3, :3] = G @ rest_poses[i, :, :3, :3]  # world-orient: the bone's world orientation
            deltas[i, 0, :3, 3] = heads[i, 0]
        out = model(pose_parameters=torch.as_tensor(deltas, dtype=model.dtype), phenotype_kwargs=ph,
                    pose_parameterization="world-orient")
        v = out["vertices"].detach().numpy()
        bone_heads = out["bone_poses"].detach().numpy()[:, :, :3, 3]
        j = np.zeros((b, NUM_SMPLX_JOINTS, 3))
        for k, name in enumerate(SMPLX_JOINTS):
            if name == "jaw":
                continue
            if name.endswith("_foot"):
                s = "L" if name.startswith("left") else "R"
                j[:, k] = bone_heads[:, [idx[f"toe{t}-1.{s}"] for t in range(1, 6)]].mean(1)
                continue
            j[:, k] = bone_heads[:, idx[groups[name][0]]]
        verts.append(v)
        joints.append(j)
    v = np.concatenate(verts)
    j = np.concatenate(joints)
    v = np.stack([v[..., 0], v[..., 2], -v[..., 1]], -1)
    j = np.stack([j[..., 0], j[..., 2], -j[..., 1]], -1)
    j[:, SMPLX_JOINTS.index("jaw")] = j[:, SMPLX_JOINTS.index("head")] + JAW_OFFSET_FROM_HEAD
    return {"vertices": v, "joints": j}


def smplx_weights(model: Anny) -> np.ndarray:
    """Anny's skinning weights summed into SMPL-X joints: [V, 55], rows summing to 1."""
    labels = list(model.bone_labels)
    bone_to_joint = np.full(len(labels), -1)
    for k, name in enumerate(SMPLX_JOINTS):
        for b in joint_groups()[name]:
            bone_to_joint[labels.index(b)] = k
    missing = [labels[i] for i in np.nonzero(bone_to_joint < 0)[0]]
    if missing:
        raise RuntimeError(f"Anny bones without a SMPL-X joint: {missing}")
    w = model.vertex_bone_weights.detach().numpy().astype(np.float64)
    bi = model.vertex_bone_indices.detach().numpy()
    out = np.zeros((w.shape[0], NUM_SMPLX_JOINTS))
    np.add.at(out, (np.repeat(np.arange(w.shape[0]), w.shape[1]), bone_to_joint[bi.ravel()]), w.ravel())
    return out / out.sum(1, keepdims=True)


def faces(model: Anny) -> np.ndarray:
    """The model's triangles: its quads split by :func:`split_quads` on the rest mesh."""
    return split_quads(model.template_vertices.detach().numpy(), model.faces.detach().numpy())


def split_quads(vertices: np.ndarray, quads: np.ndarray, rel_tol: float = 1e-9) -> np.ndarray:
    """Quads [Q, 4] (a, b, c, d) → triangles [2Q, 3], each quad along its shorter diagonal, as Anny's own split
    does: (a, b, c), (c, d, a) for a–c, else (a, b, d), (d, b, c). Diagonals equal to within ``rel_tol`` (symmetric
    quads, where Anny's own choice follows the last bits of a CPU's arithmetic) take a–c, so the split is the same
    on every machine."""
    v = np.asarray(vertices, dtype=np.float64)
    q = np.asarray(quads, dtype=np.int64)
    ac = ((v[q[:, 0]] - v[q[:, 2]]) ** 2).sum(1)
    bd = ((v[q[:, 1]] - v[q[:, 3]]) ** 2).sum(1)
    along_bd = bd < ac * (1.0 - rel_tol)
    tris = np.where(along_bd[:, None, None], np.stack([q[:, [0, 1, 3]], q[:, [3, 1, 2]]], 1),
                    np.stack([q[:, [0, 1, 2]], q[:, [2, 3, 0]]], 1))
    return tris.reshape(-1, 3)
