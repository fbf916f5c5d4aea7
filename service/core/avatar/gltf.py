"""The rigged avatar as binary glTF 2.0 (pygltflib): a skinned body, its SMPL-X skeleton as joint nodes, the
reach clip as an animation, and static meshes (object, receptacle, guiding hand) beside it.

Layout (glTF is y-up, metres): a root node ``world`` carries the z-up → y-up rotation; under it the joint nodes
(``pelvis`` first, named and nested as SMPL-X's kinematic tree, translations = rest offsets, rotations = the
grasp's local rotations, so they equal the SMPL-X parameters) and the static meshes in the request's world
coordinates. The skinned mesh node ``body`` sits at the scene root without a transform (as the specification asks):
its vertices are the shaped rest body in the y-up frame and each inverse bind matrix is the inverse of its joint's
rest transform, so the standard formula Σ w·(joint world matrix · inverse bind matrix)·v poses it.
Pose correctives, where the asset has them, are morph targets animated with the clip (:mod:`.correctives`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pygltflib as g
import trimesh
from scipy.spatial.transform import Rotation

from service.core.avatar.correctives import MorphTargets
from service.core.avatar.reach_clip import Clip
from service.core.avatar.rig import Influences, Rig

Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # (x, y, z) → (x, z, −y)
WORLD_NODE = "world"
BODY_NODE = "body"
CLIP_NAME = "reach"


def srgb_to_linear(c: Sequence[float]) -> list[float]:
    """Display colour → glTF's linear base colour factor."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).tolist()


@dataclass
class _Buffer:
    """One binary buffer, built accessor by accessor (4-byte aligned)."""

    gltf: g.GLTF2
    blob: bytearray = field(default_factory=bytearray)

    def accessor(self, data: np.ndarray, kind: str, *, target: int | None = None, bounds: bool = False) -> int:
        data = np.ascontiguousarray(data)
        component = {np.dtype(np.float32): g.FLOAT, np.dtype(np.uint8): g.UNSIGNED_BYTE,
                     np.dtype(np.uint16): g.UNSIGNED_SHORT, np.dtype(np.uint32): g.UNSIGNED_INT}[data.dtype]
        self.blob.extend(b"\0" * (-len(self.blob) % 4))
        view = g.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=data.nbytes, target=target)
        self.blob.extend(data.tobytes())
        self.gltf.bufferViews.append(view)
        count = len(data)
        flat = data.reshape(count, -1)
        acc = g.Accessor(bufferView=len(self.gltf.bufferViews) - 1, componentType=component, count=count, type=kind)
        if bounds:
            acc.min = flat.min(0).astype(np.float64).tolist()
            acc.max = flat.max(0).astype(np.float64).tolist()
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1


def _material(gltf: g.GLTF2, name: str, colour: Sequence[float]) -> int:
    gltf.materials.append(g.Material(name=name, doubleSided=True, pbrMetallicRoughness=g.PbrMetallicRoughness(
        baseColorFactor=[*srgb_to_linear(colour), 1.0], metallicFactor=0.0, roughnessFactor=0.8)))
    return len(gltf.materials) - 1


def _quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] → unit quaternions (x, y, z, w), each in the hemisphere of the one before
    along the first axis (so an engine's slerp between keyframes takes the short way)."""
    q = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat().reshape(*r.shape[:-2], 4)
    if q.ndim == 3:
        for k in range(1, len(q)):
            flip = (q[k] * q[k - 1]).sum(-1) < 0
            q[k, flip] *= -1
    return q


def _indices(faces: np.ndarray) -> np.ndarray:
    return faces.reshape(-1).astype(np.uint16 if faces.max() < 65535 else np.uint32)


def avatar_gltf(rig: Rig, clip: Clip, skin_weights: Influences, morphs: MorphTargets,
                statics: Sequence[tuple[str, trimesh.Trimesh, Sequence[float]]], *, body_colour: Sequence[float],
                extras: dict | None = None, generator: str = "grasp-service") -> bytes:
    """GLB bytes of the rigged, animated avatar posed as the clip's last keyframe, with ``statics`` (name, world
    mesh, display colour) under the world node; ``extras`` go into ``asset.extras``."""
    gltf = g.GLTF2(asset=g.Asset(version="2.0", generator=generator, extras=extras or {}))
    buf = _Buffer(gltf)
    q_world = Rotation.from_matrix(Z_UP_TO_Y_UP).as_quat()
    n_joints = len(rig.names)
    final = clip.pose.frame(-1)
    rest_quats = _quat(final.rotations[0])
    offsets = rig.offsets
    # nodes: 0 world, 1 … J the joints, J+1 the skinned body, then the statics
    gltf.nodes.append(g.Node(name=WORLD_NODE, rotation=q_world.tolist(), children=[1]))
    for j, name in enumerate(rig.names):
        t = final.root[0] if j == 0 else offsets[j]
        children = [1 + c for c in np.flatnonzero(rig.parents == j).tolist()]
        gltf.nodes.append(g.Node(name=name, translation=t.tolist(), rotation=rest_quats[j].tolist(),
                                 children=children or None))
    body_node = len(gltf.nodes)
    gltf.nodes.append(g.Node(name=BODY_NODE, mesh=0, skin=0))

    # the skinned body: rest vertices and normals in the y-up frame, influences, morph targets
    rest = trimesh.Trimesh(rig.rest_vertices, rig.faces, process=False)
    positions = (rig.rest_vertices @ Z_UP_TO_Y_UP.T).astype(np.float32)
    normals = np.asarray(rest.vertex_normals, dtype=np.float64) @ Z_UP_TO_Y_UP.T
    normals = (normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(np.float32)
    attrs = g.Attributes(POSITION=buf.accessor(positions, g.VEC3, target=g.ARRAY_BUFFER, bounds=True),
                         NORMAL=buf.accessor(normals, g.VEC3, target=g.ARRAY_BUFFER))
    k = skin_weights.joints.shape[1]
    for i in range(0, k, 4):
        setattr(attrs, f"JOINTS_{i // 4}", buf.accessor(skin_weights.joints[:, i:i + 4], g.VEC4,
                                                        target=g.ARRAY_BUFFER))
        setattr(attrs, f"WEIGHTS_{i // 4}", buf.accessor(skin_weights.weights[:, i:i + 4], g.VEC4,
                                                         target=g.ARRAY_BUFFER))
    targets = [{"POSITION": buf.accessor((d @ Z_UP_TO_Y_UP.T).astype(np.float32), g.VEC3, target=g.ARRAY_BUFFER,
                                         bounds=True)} for d in morphs.targets]
    prim = g.Primitive(attributes=attrs, indices=buf.accessor(_indices(rig.faces), g.SCALAR,
                                                              target=g.ELEMENT_ARRAY_BUFFER),
                       material=_material(gltf, BODY_NODE, body_colour), targets=targets or None)
    gltf.meshes.append(g.Mesh(name=BODY_NODE, primitives=[prim],
                              weights=morphs.weights[-1].tolist() if targets else None,
                              extras={"targetNames": morphs.names} if targets else {}))
    ibm = np.zeros((n_joints, 4, 4))
    ibm[:, :3, :3] = Z_UP_TO_Y_UP.T  # inverse of (rotate to y-up) ∘ (translate to the rest joint)
    ibm[:, :3, 3] = -rig.rest_joints
    ibm[:, 3, 3] = 1.0
    # glTF matrices are column-major: write each transposed
    gltf.skins.append(g.Skin(name="smplx", skeleton=1, joints=list(range(1, 1 + n_joints)),
                             inverseBindMatrices=buf.accessor(ibm.transpose(0, 2, 1).astype(np.float32), g.MAT4)))

    # static meshes: world coordinates under the world node
    for name, mesh, colour in statics:
        verts = np.asarray(mesh.vertices, dtype=np.float32)
        prim = g.Primitive(attributes=g.Attributes(POSITION=buf.accessor(verts, g.VEC3, target=g.ARRAY_BUFFER,
                                                                         bounds=True)),
                           indices=buf.accessor(_indices(np.asarray(mesh.faces)), g.SCALAR,
                                                target=g.ELEMENT_ARRAY_BUFFER),
                           material=_material(gltf, name, colour))
        gltf.meshes.append(g.Mesh(name=name, primitives=[prim]))
        gltf.nodes.append(g.Node(name=name, mesh=len(gltf.meshes) - 1))
        gltf.nodes[0].children.append(len(gltf.nodes) - 1)

    _animation(gltf, buf, clip, morphs, body_node)
    gltf.scenes.append(g.Scene(name="grasp", nodes=[0, body_node]))
    gltf.scene = 0
    gltf.buffers.append(g.Buffer(byteLength=len(buf.blob)))
    gltf.set_binary_blob(bytes(buf.blob))
    return b"".join(gltf.save_to_bytes())


def _animation(gltf: g.GLTF2, buf: _Buffer, clip: Clip, morphs: MorphTargets, body_node: int) -> None:
    """The clip as one animation: every joint's rotation, the root's translation, the morph weights."""
    times = buf.accessor(clip.times.astype(np.float32), g.SCALAR, bounds=True)
    quats = _quat(clip.pose.rotations)  # [K, J, 4]
    samplers, channels = [], []

    def channel(node: int, path: str, values: np.ndarray) -> None:
        kind = {1: g.SCALAR, 3: g.VEC3, 4: g.VEC4}[values.shape[1]] if values.ndim == 2 else g.SCALAR
        samplers.append(g.AnimationSampler(input=times, output=buf.accessor(values.astype(np.float32), kind),
                                           interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                           target=g.AnimationChannelTarget(node=node, path=path)))

    for j in range(quats.shape[1]):
        channel(1 + j, "rotation", quats[:, j])
    channel(1, "translation", clip.pose.root)
    if len(morphs.targets):
        channel(body_node, "weights", morphs.weights.reshape(-1))
    gltf.animations.append(g.Animation(name=CLIP_NAME, samplers=samplers, channels=channels,
                                       extras={"fps": clip.spec.fps, "duration_s": clip.duration_s}))
