"""The bundled sample scenes: procedural objects on procedural furniture, each as a ready whole-body request
(meshes as base64 binary PLY, right hand, one sample, the fast profile, a fixed seed so a sample gives the same
avatar every time), built once per process."""

from __future__ import annotations

import base64
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from service.core.bundle import ModelBundle
from service.core.cache import once_per
from service.procedural import scenes


@dataclass(frozen=True)
class SampleSpec:
    title: str
    description: str
    build: Callable[[], scenes.Scene]
    seed: int = 7


def _cup_on_table() -> scenes.Scene:
    return scenes.Scene(name="cup_on_table", object=scenes.place(scenes.cup(), 0.0, -0.2, 0.75),
                        receptacle=scenes.table(width=1.0))


SAMPLES: dict[str, SampleSpec] = {
    "mug_on_shelf": SampleSpec("Mug on a shelf", "The demo scene: a mug near the front of the 0.90 m shelf of an "
                               "open shelf unit (open side towards −y).", scenes.sample_scene),
    "cup_on_table": SampleSpec("Cup on a table", "A cup 20 cm from the front edge of a 0.75 m table.",
                               _cup_on_table),
}


def ply(mesh: trimesh.Trimesh) -> dict:
    """A mesh as a ``MeshIn`` of base64 binary PLY (float32 vertices)."""
    m = trimesh.Trimesh(np.asarray(mesh.vertices, dtype=np.float32), mesh.faces, process=False)
    return {"data": base64.b64encode(trimesh.exchange.ply.export_ply(m, encoding="binary")).decode(), "format": "ply"}


def _scene(bundle: ModelBundle, name: str) -> scenes.Scene:
    return once_per(bundle, ("sample_scene", name), SAMPLES[name].build)


def list_samples(bundle: ModelBundle) -> list[dict]:
    out = []
    for name, spec in SAMPLES.items():
        sc = _scene(bundle, name)
        out.append({"name": name, "title": spec.title, "description": spec.description,
                    "object_faces": len(sc.object.faces), "receptacle_faces": len(sc.receptacle.faces)})
    return out


def sample_request(bundle: ModelBundle, name: str) -> dict:
    """The whole-body request of sample ``name`` (KeyError if there is none)."""
    if name not in SAMPLES:
        raise KeyError(name)

    def build() -> dict:
        sc = _scene(bundle, name)
        return {"object": {"mesh": ply(sc.object)}, "receptacle": {"mesh": ply(sc.receptacle)}, "hand": "right",
                "num_samples": 1, "seed": SAMPLES[name].seed, "optimization": {"profile": "fast"}}

    return once_per(bundle, ("sample_request", name), build)
