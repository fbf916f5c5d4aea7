"""The vertex index sets (into the SMPL-X mesh) that the whole-body losses read, from the body's annotations."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class BodyIndexSets:
    """Vertex indices (into the full SMPL-X mesh) that the losses read."""

    simplified: np.ndarray  # [P] penetration subset
    adjacency: np.ndarray  # [E, 2] edges between positions in ``simplified``
    hand: np.ndarray  # [H] body vertex of MANO vertex i of the grasping side
    emphasis: np.ndarray  # [K] positions in ``hand`` given extra weight (wrist/palm)
    gaze: tuple[int, int]  # (back of head, between the eyes)
    soles: np.ndarray  # foot vertices near the sole, for the floor term of the subset body
    contact: np.ndarray  # positions in ``hand`` attracted to the object in the contact stage
    finger: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # [H] finger of each, −1 palm
    palm_pair: tuple[int, int] | None = None  # positions in ``hand``: unit(v[b] − v[a]) points out of the palm
    head: np.ndarray | None = None  # positions in ``simplified`` on the head (kept out of the receptacle's hull)
    mass: np.ndarray | None = None  # [P] masses of ``simplified``: Σ m·v is the centre of mass (bodies/mass.py)
    support_leg: np.ndarray | None = None  # [len(soles) + P] leg of each sole and simplified vertex (the Poser's
    # support group): 0 left, 1 right, −1 neither

    @classmethod
    def from_annotations(cls, annotations: dict, side: str, mano_weights: np.ndarray,
                         rest_vertices: np.ndarray) -> BodyIndexSets:
        """From the stand-in annotations; ``mano_weights`` [H, 16] (the MANO skinning weights) picks the
        wrist/palm emphasis set — vertices skinned mostly to the wrist, the stand-in's counterpart of the
        reference's 112 ``interesting_vertices_larger``; ``rest_vertices`` finds the soles."""
        s = annotations["smplx"]
        feet = np.asarray(s["feet_vertices"], dtype=np.int64)
        up = rest_vertices[feet, 1]  # canonical frame is y-up
        soles = feet[up < up.min() + 0.01][::4]
        mano = annotations.get("mano", {})
        contact = np.asarray(mano.get("interaction_vertices", []), dtype=np.int64)
        return cls(simplified=np.asarray(s["simplified_vertices"], dtype=np.int64),
                   adjacency=np.asarray(s["simplified_adjacency"], dtype=np.int64),
                   hand=np.asarray(s[f"{side}_hand_vertices"], dtype=np.int64),
                   emphasis=np.flatnonzero(np.argmax(mano_weights, 1) == 0),
                   gaze=(int(s["gaze_vertices"][1]), int(s["gaze_vertices"][0])), soles=soles, contact=contact,
                   finger=finger_labels(mano_weights))


def finger_labels(mano_weights: np.ndarray) -> np.ndarray:
    """Finger of each MANO vertex (0 index, 1 middle, 2 pinky, 3 ring, 4 thumb; −1 palm) from its skinning."""
    j = np.argmax(np.asarray(mano_weights), 1)
    return np.where(j > 0, (j - 1) // 3, -1)
