"""Regenerate the bundled request examples: ``python openapi/examples/generate.py``."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import trimesh

from service.procedural import scenes

HERE = Path(__file__).parent


def _mesh(m) -> dict:
    return {"vertices": np.round(m.vertices, 6).tolist(), "faces": m.faces.tolist()}


def reaching_field_shelf() -> dict:
    """A cup on the middle shelf (0.90 m) of an open shelf unit, right hand, five samples."""
    sc = scenes.shelf_scene("mid")
    cup = scenes.cup(sections=16)
    return {
        "object": {"mesh": _mesh(cup), "pose": {"translation": [0.0, -0.05, 0.90],
                                                "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}},
        "receptacle": {"mesh": _mesh(sc.receptacle)},
        "hand": "right",
        "num_samples": 5,
        "seed": 42,
    }


def _ply(m) -> dict:
    """A mesh as base64 binary PLY (float32 vertices): compact, and recognised by its bytes in the scene cache."""
    mesh = trimesh.Trimesh(np.asarray(m.vertices, dtype=np.float32), m.faces, process=False)
    return {"data": base64.b64encode(trimesh.exchange.ply.export_ply(mesh, encoding="binary")).decode(),
            "format": "ply"}


def wholebody_shelf() -> dict:
    """The demo scene (a mug near the front of the 0.90 m shelf of a shelf unit) as a whole-body job request."""
    sc = scenes.sample_scene()
    return {
        "object": {"mesh": _ply(sc.object)},
        "receptacle": {"mesh": _ply(sc.receptacle)},
        "hand": "right",
        "num_samples": 1,
        "seed": 7,
        "optimization": {"profile": "fast"},
    }


def wholebody_small() -> dict:
    """The cup on the shelf of ``reaching_field_shelf`` as a short whole-body job (one sample, 30 iterations a stage):
    the OpenAPI document's example, which the contract fuzzing submits to reach the job routes."""
    scene = reaching_field_shelf()
    return {"object": scene["object"], "receptacle": scene["receptacle"], "hand": "right", "num_samples": 1,
            "seed": 7, "optimization": {"profile": "fast", "max_iterations": 30}}


def grasp_cup() -> dict:
    """Two right-hand grasps of a cup at 0.90 m, the hand coming from the front (−y), seed 0."""
    return {
        "object": {"mesh": _mesh(scenes.cup(sections=24)), "pose": {"translation": [0.0, -0.05, 0.90],
                                                                   "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}},
        "hand": "right",
        "approach_direction": [0.0, -1.0, 0.0],
        "num_samples": 2,
        "seed": 0,
    }


EXAMPLES = {"reaching_field_shelf.json": reaching_field_shelf, "wholebody_shelf.json": wholebody_shelf,
            "grasp_cup.json": grasp_cup, "wholebody_small.json": wholebody_small}

if __name__ == "__main__":
    for name, make in EXAMPLES.items():
        path = HERE / name
        path.write_text(json.dumps(make(), separators=(",", ":")) + "\n")
        print(f"wrote {path}")
