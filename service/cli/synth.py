"""``synth``: the training data the project makes itself (reaching bodies for CReach, grasps for CGrasp)."""

from __future__ import annotations

from pathlib import Path

import click

from service.cli.compute import set_torch_threads
from service.cli.output import command_line, path_option


@click.group()
def synth() -> None:
    """Training-data synthesis (reaching bodies, grasps)."""


@synth.command("reaches")
@click.option("--count", default=50_000, show_default=True, help="Bodies to make (right reaches and their mirrors).")
@path_option("--out", file_okay=False, required=True, help="Output folder (shards per split and manifest.json).")
@click.option("--seed", default=0, show_default=True, help="Seed; the same seed and count give the same files.")
@click.option("--time-limit", default=None, type=float, help="Stop starting new batches after this many minutes.")
@click.option("--shard-size", default=8000, show_default=True, help="Records per shard file.")
@click.option("--preview/--no-preview", default=True, show_default=True,
              help="Also render preview.png (random samples by height band).")
def synth_reaches(count: int, out: Path, seed: int, time_limit: float | None, shard_size: int, preview: bool) -> None:
    """Reaching bodies for CReach: batched IK on the stand-in SMPL-X, verified with smplx, mirrored to the left."""
    from service.training.synth.reaches import generate, load_split, render_preview

    manifest = generate(count, out, seed=seed, shard_size=shard_size,
                        time_limit_s=None if time_limit is None else time_limit * 60.0, command=command_line())
    acc = manifest["acceptance"]
    click.echo(f"wrote {manifest['count']} bodies to {out} ({manifest['stopped']}); candidate acceptance "
               f"{acc['candidate_acceptance']:.2f}, targets reached {acc['target_acceptance']:.2f}, "
               f"{manifest['timing']['bodies_per_s']:.2f} bodies/s")
    if preview and manifest["count"]:
        click.echo(f"wrote {render_preview(load_split(out, 'train'), out / 'preview.png', seed=seed)}")


@synth.command("grasps")
@click.option("--objects", "n_objects", default=100, show_default=True,
              help="Objects of the split (round-robin over the families).")
@click.option("--per-object", default=10, show_default=True, help="Accepted grasps wanted per object (at most).")
@path_option("--out", file_okay=False, required=True,
             help="Output folder: grasps_<split>_<k>.npz shards and manifest_<split>.json.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="train", show_default=True)
@click.option("--seed", default=0, show_default=True, help="Seed; the same seed and arguments give the same files.")
@click.option("--object-seed", default=0, show_default=True, help="Seed of the procedural object list.")
@click.option("--shard-size", default=4000, show_default=True, help="Grasps per shard file.")
@click.option("--time-limit", default=None, type=float, help="Stop starting new objects after this many minutes.")
def synth_grasps(n_objects: int, per_object: int, out: Path, split: str, seed: int, object_seed: int,
                 shard_size: int, time_limit: float | None) -> None:
    """MANO grasps on procedural objects for CGrasp: pre-shape, approach, close, optimise, check (force closure)."""
    from tqdm import tqdm

    from service.training.synth.grasps import synthesize_dataset

    set_torch_threads(1)
    with tqdm(total=n_objects * per_object, unit="grasp", desc=f"grasps {split}") as bar:
        def on_object(object_id, res) -> None:
            bar.set_postfix_str(f"{object_id}: {len(res.grasps)}/{res.candidates}")
            bar.update(per_object - len(res.grasps))  # the object's share of the total is done

        manifest = synthesize_dataset(out, n_objects, per_object, split=split, seed=seed, object_seed=object_seed,
                                      shard_size=shard_size, command=command_line(),
                                      progress=lambda n: bar.update(n), on_object=on_object,
                                      time_budget_s=None if time_limit is None else time_limit * 60.0)
    click.echo(f"wrote {manifest['count']} grasps ({split}) from {manifest['n_objects']} objects to {out}; "
               f"acceptance {manifest['acceptance_rate']:.3f}, {manifest['timings']['accepted_per_minute']:.1f} "
               f"grasps/min")


def _shard_range(value: str) -> range:
    """``A:B`` or ``A:B:S`` (Python's slice notation, B excluded) → the shard numbers."""
    try:
        parts = [int(x) for x in value.split(":")]
        if len(parts) not in (2, 3) or parts[0] < 0 or parts[1] <= parts[0] or (len(parts) == 3 and parts[2] < 1):
            raise ValueError
    except ValueError:
        raise click.BadParameter(f"expected A:B or A:B:S with 0 <= A < B and S >= 1, got {value!r}") from None
    return range(*parts)


@synth.command("grasp-shards")
@path_option("--out", file_okay=False, required=True, help="Dataset folder (shards go to its shards/ folder).")
@click.option("--shards", "shard_range", required=True, help="Shard numbers A:B or A:B:S (B excluded).")
@click.option("--per-family", default=2, show_default=True, help="Instances of every family per shard.")
@click.option("--per-object", default=16, show_default=True, help="Accepted grasps wanted per object (at most).")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="train", show_default=True)
@click.option("--seed", default=0, show_default=True, help="Seed; a shard depends only on it, its number and the "
              "arguments.")
@click.option("--object-seed", default=0, show_default=True, help="Seed of the procedural object list.")
@click.option("--catalogue", type=click.Choice(["v1", "v2"]), default="v2", show_default=True,
              help="Object catalogue whose solid families the shards draw from (v1: the first 16 families).")
@click.option("--time-limit", default=None, type=float, help="Start no new shard after this many minutes.")
def synth_grasp_shards(out: Path, shard_range: str, per_family: int, per_object: int, split: str, seed: int,
                       object_seed: int, catalogue: str, time_limit: float | None) -> None:
    """Resumable grasp synthesis in seeded shards: finished shards are skipped, others (re)made; then run
    `synth grasp-index` to gather them into the split's manifest."""
    from tqdm import tqdm

    from service.training.synth.grasps.shards import synthesize_shards

    shards = _shard_range(shard_range)
    set_torch_threads(1)
    with tqdm(total=len(shards), unit="shard", desc=f"grasp shards {split}") as bar:
        def on_shard(k: int, manifest: dict, skipped: bool) -> None:
            bar.set_postfix_str(f"shard {k}: {manifest['count']} grasps" + (" (already made)" if skipped else ""))
            bar.update(1)

        made = synthesize_shards(out, shards, per_family, per_object, split=split, seed=seed,
                                 object_seed=object_seed, command=command_line(), on_shard=on_shard,
                                 catalogue=catalogue,
                                 time_budget_s=None if time_limit is None else time_limit * 60.0)
    click.echo(f"made {len(made)} shard(s) under {out}; run `grasp-service synth grasp-index --out {out}`")


@synth.command("grasp-index")
@path_option("--out", file_okay=False, required=True, help="Dataset folder holding shards/.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="train", show_default=True)
def synth_grasp_index(out: Path, split: str) -> None:
    """Write manifest_<split>.json over the finished shards (what training and `load_grasps` read)."""
    from service.training.synth.grasps.shards import index_shards

    m = index_shards(out, split, command=command_line())
    click.echo(f"{out}/manifest_{split}.json: {m['count']} grasps on {m['n_objects_with_grasps']} objects (of "
               f"{m['n_objects']} drawn) from {len(m['shards'])} shards (unfinished: "
               f"{m['made_in_shards']['unfinished'] or 'none'})")


@synth.command("objects")
@click.option("--catalogue", default="v2", show_default=True, help="Object catalogue (v1: the 16 first families).")
@click.option("--per-family", default=6, show_default=True, help="Instances per family in the preview grid.")
@path_option("--preview", default=None, dir_okay=False, help="Write the preview grid here (two families a row).")
@click.option("--survey", "n_survey", default=0, show_default=True,
              help="Build this many instances per family and report time, validity and sizes (0: no survey).")
@path_option("--survey-out", default=None, dir_okay=False, help="Write the survey as JSON here.")
@click.option("--seed", default=0, show_default=True, help="Seed of the object list.")
def synth_objects(catalogue: str, per_family: int, preview: Path | None, n_survey: int, survey_out: Path | None,
                  seed: int) -> None:
    """The procedural object families: a preview grid and a per-family survey (generation time, validity)."""
    import json

    from service.procedural.objects import CATALOGUES
    from service.procedural.survey import render_preview, survey_families

    if catalogue not in CATALOGUES:
        raise click.BadParameter(f"one of {sorted(CATALOGUES)}", param_hint="--catalogue")
    if preview is not None:
        click.echo(f"wrote {render_preview(preview, per_family=per_family, catalogue=catalogue, seed=seed)}")
    if n_survey:
        report = survey_families(n_survey, seed=seed, catalogue=catalogue)
        report["command"] = command_line()
        for fam, r in report["families"].items():
            click.echo(f"{fam:15s} valid {r['valid']}/{r['instances']} (first draw {r['valid_first_draw']}), "
                       f"{r['ms']['p50']:.0f} ms p50 / {r['ms']['p90']:.0f} p90 / {r['ms']['max']:.0f} max, "
                       f"{r['vertices'].get('p50', 0)} vertices, {r['extent_cm'].get('min', 0)}–"
                       f"{r['extent_cm'].get('max', 0)} cm")
        if survey_out is not None:
            survey_out.parent.mkdir(parents=True, exist_ok=True)
            survey_out.write_text(json.dumps(report, indent=1) + "\n")
            click.echo(f"wrote {survey_out}")
