"""``grasp-service demo``: the bundled sample scene (a mug on a shelf unit) end to end, no server needed."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import click

from service.cli.compute import set_torch_threads
from service.cli.output import path_option, write_json
from service.core.paths import REPO_ROOT

METRIC_LABELS = (
    ("body_receptacle_penetration_pct", "body–receptacle penetration", "%"),
    ("hand_object_penetration_pct", "hand–object penetration", "%"),
    ("hand_object_contact_ratio", "hand–object contact ratio", ""),
    ("hand_match_error_mm", "hand match error", "mm"),
    ("lowest_vertex_z_m", "lowest vertex z", "m"),
    ("gaze_angle_deg", "gaze angle", "°"),
    ("touching", "hand touches the object", ""),
    ("grasping_arm_through_receptacle", "grasping arm through it", ""),
    ("free_arm_through_receptacle", "free arm through it", ""),
    ("balanced", "balanced", ""),
    ("balance_margin_cm", "balance margin", "cm"),
    ("left_leg_supported", "left leg supported", ""),
    ("right_leg_supported", "right leg supported", ""),
    ("trunk_lean_deg", "trunk lean", "°"),
    ("head_in_receptacle_share", "head inside the receptacle", ""),
)


def run_demo(out_dir: Path, *, hand: str = "right", num_samples: int = 1, seed: int = 0, profile: str = "fast",
             gender: str = "neutral", log: Callable[..., None] = print) -> dict:
    """Synthesise whole-body grasps of the sample scene; write result.json, scene.glb and preview.png (sample 0)
    into ``out_dir``; returns the result dict."""
    import numpy as np

    from service.core.bundle import ModelBundle
    from service.core.export import scene_glb, scene_png
    from service.core.wholebody.pipeline import scene_meshes, synthesize_wholebody
    from service.procedural.scenes import sample_scene

    set_torch_threads(1)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bundle = ModelBundle.load(torch_threads=1)
    scene = sample_scene()
    t1 = time.perf_counter()
    log(f"scene: {scene.name} — object {len(scene.object.faces)} faces at "
        f"z {scene.object.bounds[0][2]:.2f}–{scene.object.bounds[1][2]:.2f} m, receptacle "
        f"{len(scene.receptacle.faces)} faces; {hand} hand, {num_samples} sample(s), profile {profile}, seed {seed}")
    result = synthesize_wholebody(bundle, scene.object, scene.receptacle, hand, num_samples=num_samples, seed=seed,
                                  gender=gender, profile=profile)
    t2 = time.perf_counter()
    doc = {"scene": scene.name, **result.as_dict(), "timing_ms": {"load": 1000 * (t1 - t0),
                                                                 "synthesis": 1000 * (t2 - t1)}}
    write_json(out_dir / "result.json", doc, indent=1, announce=False)
    parts = scene_meshes(bundle, result.samples[0].as_dict(), scene.object, scene.receptacle)
    (out_dir / "scene.glb").write_bytes(scene_glb(parts))
    (out_dir / "preview.png").write_bytes(scene_png(parts, size=360,
                                                  approach_direction=result.samples[0].approach_direction))
    for i, s in enumerate(result.samples):
        log(f"sample {i}: approach direction {np.round(s.approach_direction, 3).tolist()}, "
            f"translated back: {s.translated_back}")
        for key, label, unit in METRIC_LABELS:
            v = s.metrics[key]
            text = str(v) if isinstance(v, bool) or v is None else f"{v:.3f}"
            log(f"  {label:<28} {text} {unit}".rstrip())
    log("stage timings (ms, whole batch): " + ", ".join(f"{k[:-3]} {v:.0f}" for k, v in result.timings.items()))
    log(f"optimisation iterations: {result.iterations}")
    log(f"wrote {out_dir / 'result.json'}, {out_dir / 'scene.glb'} (glTF y-up: a root rotation from the z-up "
        f"world), {out_dir / 'preview.png'}")
    return doc


@click.command()
@path_option("--out", "out_dir", default=REPO_ROOT / "demo-out", file_okay=False,
             help="Folder for result.json, scene.glb and preview.png.")
@click.option("--hand", type=click.Choice(["right", "left"]), default="right", show_default=True)
@click.option("--samples", default=1, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--profile", type=click.Choice(["fast", "paper"]), default="fast", show_default=True)
def demo(out_dir: Path, hand: str, samples: int, seed: int, profile: str) -> None:
    """Run the bundled sample scene (a mug on a shelf unit) end to end without a server."""
    run_demo(out_dir, hand=hand, num_samples=samples, seed=seed, profile=profile, log=click.echo)
