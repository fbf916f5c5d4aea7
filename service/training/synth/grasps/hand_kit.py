"""The right MANO hand as the grasp synthesiser uses it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
import trimesh

from service.core.bodies.lean_mano import SkinnedHand
from service.core.bodies.palm import palm_direction, palmar_vertices
from service.training.synth.grasps.fingers import FINGER_JOINTS, FINGERS, FingerModel

if TYPE_CHECKING:
    from service.core.bodies.models import ManoHand

HAND_ASSET = "standin-mano-right"


class HandKit:
    """The right MANO hand and what the synthesiser derives from it once: vertex groups per link and finger,
    inner (palmar) vertices, fingertips, the palm-direction pair, the 99 interaction vertices."""

    def __init__(self, hand: ManoHand | None = None, annotations: dict | None = None) -> None:
        if hand is None or annotations is None:
            from service.core.bodies.registry import BodyModels

            bm = BodyModels()
            hand = hand if hand is not None else bm.get(HAND_ASSET)
            annotations = annotations if annotations is not None else bm.annotations(HAND_ASSET)
        self.hand = hand
        self.skinned = SkinnedHand(hand.model)
        self.faces = np.asarray(hand.faces, dtype=np.int64)
        ann = annotations["mano"]
        self.palm_pair = tuple(int(i) for i in ann["palm_direction_vertices"])
        self.interaction_ids = np.asarray(ann["interaction_vertices"], dtype=np.int64)
        self.fingertips = {k: int(v) for k, v in ann["fingertips"].items()}
        with torch.no_grad():
            rest = hand(betas=torch.zeros(1, 10))
        self.rest_vertices = rest.vertices[0].double().numpy()
        self.rest_joints = rest.joints[0, :16].double().numpy()
        self.palm_normal = palm_direction(self.rest_vertices, self.palm_pair)
        self.fingers = FingerModel(self.rest_joints, self.palm_normal)
        w = hand.model.lbs_weights.detach().numpy()
        self.link = w.argmax(1)  # the joint (0..15) each vertex follows most
        self.finger_of_vertex = np.full(len(self.link), -1)
        for fi, f in enumerate(FINGERS):
            self.finger_of_vertex[np.isin(self.link, FINGER_JOINTS[f])] = fi
        normals = trimesh.Trimesh(self.rest_vertices, self.faces, process=False).vertex_normals
        self.rest_normals = np.asarray(normals)
        self.inner = inner = palmar_vertices(self.rest_vertices, self.faces, self.rest_joints, w, self.palm_pair)
        # contact regions per finger: inner vertices of the middle and distal links (thumb: all three)
        self.finger_regions = []
        for f in FINGERS:
            ids = FINGER_JOINTS[f]
            links = ids if f == "thumb" else ids[1:]
            self.finger_regions.append(np.nonzero(inner & np.isin(self.link, links))[0])
        self.palm_region = np.nonzero(inner & (self.link == 0))[0]
        # collision spheres: points along each finger's bones (joint, midpoints, tip)
        self.tip_ids = np.array([self.fingertips[f] for f in FINGERS])

    def forward(self, global_orient: torch.Tensor, transl: torch.Tensor, params: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertices [B,V,3] and joints [B,16,3] of right hands with finger parameters ``params``."""
        return self.skinned.posed(global_orient, self.fingers.pose(params), transl)

    def palm_direction(self, vertices: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """Unit palm directions of posed hands [..., V, 3]."""
        return palm_direction(vertices, self.palm_pair)
