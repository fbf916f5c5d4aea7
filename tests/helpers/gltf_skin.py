"""An engine's view of a GLB, written from the glTF 2.0 specification alone (independent of the service's writer):
accessors, node world matrices from TRS, animation sampling (LINEAR: lerp, slerp for rotations), morph targets and
the standard skinning formula ``Σ_i w_i · (world(joint_i) · inverseBind_i) · (p + Σ_t weight_t · Δp_t)``."""

from __future__ import annotations

import numpy as np
import pygltflib as g
from scipy.spatial.transform import Rotation

DTYPES = {g.FLOAT: np.float32, g.UNSIGNED_BYTE: np.uint8, g.UNSIGNED_SHORT: np.uint16, g.UNSIGNED_INT: np.uint32}
WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class GlbFile:
    def __init__(self, data: bytes) -> None:
        self.gltf = g.GLTF2.load_from_bytes(data)
        self.blob = self.gltf.binary_blob()

    def accessor(self, index: int) -> np.ndarray:
        acc = self.gltf.accessors[index]
        view = self.gltf.bufferViews[acc.bufferView]
        width = WIDTHS[acc.type]
        dtype = np.dtype(DTYPES[acc.componentType])
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        stride = view.byteStride or width * dtype.itemsize
        raw = np.frombuffer(self.blob, dtype=np.uint8, count=stride * (acc.count - 1) + width * dtype.itemsize,
                            offset=start)
        rows = np.lib.stride_tricks.as_strided(raw, (acc.count, width * dtype.itemsize), (stride, 1))
        out = np.ascontiguousarray(rows).view(dtype).reshape(acc.count, width)
        if acc.type == "MAT4":
            out = out.reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
        return out.astype(np.float64) if dtype == np.float32 else out.astype(np.int64)

    def node_index(self, name: str) -> int:
        return next(i for i, n in enumerate(self.gltf.nodes) if n.name == name)

    def trs(self) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Each node's default (translation, rotation xyzw, scale)."""
        out = {}
        for i, n in enumerate(self.gltf.nodes):
            if n.matrix is not None and not np.allclose(n.matrix, np.eye(4).reshape(-1)):
                raise NotImplementedError("matrix nodes are not used by the service's files")
            out[i] = (np.asarray(n.translation or [0, 0, 0], float), np.asarray(n.rotation or [0, 0, 0, 1], float),
                      np.asarray(n.scale or [1, 1, 1], float))
        return out

    def world_matrices(self, trs: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> dict[int, np.ndarray]:
        local = {}
        for i, (t, r, s) in trs.items():
            m = np.eye(4)
            m[:3, :3] = Rotation.from_quat(r).as_matrix() @ np.diag(s)
            m[:3, 3] = t
            local[i] = m
        world: dict[int, np.ndarray] = {}

        def visit(i: int, parent: np.ndarray) -> None:
            world[i] = parent @ local[i]
            for c in self.gltf.nodes[i].children or []:
                visit(c, world[i])

        for root in self.gltf.scenes[self.gltf.scene or 0].nodes:
            visit(root, np.eye(4))
        return world

    def animated_trs(self, animation: int, time: float) -> tuple[dict, dict[int, np.ndarray]]:
        """The nodes' TRS and the meshes' morph weights with the animation sampled at ``time`` (LINEAR)."""
        trs = {i: list(v) for i, v in self.trs().items()}
        weights: dict[int, np.ndarray] = {}
        anim = self.gltf.animations[animation]
        for ch in anim.channels:
            sampler = anim.samplers[ch.sampler]
            assert sampler.interpolation == "LINEAR"
            t = self.accessor(sampler.input)[:, 0]
            v = self.accessor(sampler.output)
            if ch.target.path == "weights":
                v = v.reshape(len(t), -1)
            k = int(np.clip(np.searchsorted(t, time, side="right") - 1, 0, len(t) - 2))
            u = float(np.clip((time - t[k]) / (t[k + 1] - t[k]), 0.0, 1.0))
            if ch.target.path == "rotation":
                a, b = v[k], v[k + 1]
                if a @ b < 0:
                    b = -b
                val = Rotation.from_quat(np.stack([a, b]))
                from scipy.spatial.transform import Slerp
                value = Slerp([0.0, 1.0], val)([u]).as_quat()[0]
            else:
                value = (1 - u) * v[k] + u * v[k + 1]
            if ch.target.path == "weights":
                weights[ch.target.node] = value
            else:
                trs[ch.target.node][{"translation": 0, "rotation": 1, "scale": 2}[ch.target.path]] = value
        return {i: tuple(v) for i, v in trs.items()}, weights

    def skinned_positions(self, node_name: str, trs: dict | None = None,
                          morph_weights: np.ndarray | None = None, influences: int | None = None) -> np.ndarray:
        """World positions of a skinned mesh node's vertices (its own transform ignored, as the specification
        says), with the nodes at ``trs`` (default: their default TRS) and the given morph weights (default: the
        mesh's); ``influences`` uses only the first JOINTS_n/WEIGHTS_n sets that many influences cover."""
        node = self.gltf.nodes[self.node_index(node_name)]
        mesh = self.gltf.meshes[node.mesh]
        prim = mesh.primitives[0]
        skin = self.gltf.skins[node.skin]
        world = self.world_matrices(trs or self.trs())
        ibm = self.accessor(skin.inverseBindMatrices)
        joint_mats = np.stack([world[j] @ ibm[i] for i, j in enumerate(skin.joints)])
        p = self.accessor(prim.attributes.POSITION)
        targets = prim.targets or []
        w_morph = np.asarray(morph_weights if morph_weights is not None else (mesh.weights or [0.0] * len(targets)))
        for t, w in zip(targets, w_morph, strict=True):
            p = p + w * self.accessor(t["POSITION"])
        sets = []
        n = 0
        while getattr(prim.attributes, f"JOINTS_{n}", None) is not None:
            sets.append((self.accessor(getattr(prim.attributes, f"JOINTS_{n}")),
                         self.accessor(getattr(prim.attributes, f"WEIGHTS_{n}"))))
            n += 1
        if influences is not None:
            sets = sets[:influences // 4]
        out = np.zeros_like(p)
        ph = np.concatenate([p, np.ones((len(p), 1))], 1)
        for joints, weights in sets:
            for c in range(4):
                m = joint_mats[joints[:, c]]  # [V, 4, 4]
                out += weights[:, c:c + 1] * np.einsum("vab,vb->va", m, ph)[:, :3]
        return out

    def static_positions(self, node_name: str) -> np.ndarray:
        """World positions of an unskinned mesh node's vertices (its world matrix applied)."""
        i = self.node_index(node_name)
        m = self.world_matrices(self.trs())[i]
        p = self.accessor(self.gltf.meshes[self.gltf.nodes[i].mesh].primitives[0].attributes.POSITION)
        return p @ m[:3, :3].T + m[:3, 3]
