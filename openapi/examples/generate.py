"""Regenerate the bundled request examples: ``python openapi/examples/generate.py``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from service.core import scenes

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


if __name__ == "__main__":
    path = HERE / "reaching_field_shelf.json"
    path.write_text(json.dumps(reaching_field_shelf(), separators=(",", ":")) + "\n")
    print(f"wrote {path}")
