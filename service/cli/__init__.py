"""The ``grasp-service`` command."""

from __future__ import annotations

import json
from pathlib import Path

import click

from service.settings import Settings


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="grasp-service")
def main() -> None:
    """Whole-body grasp synthesis service (CWGrasp)."""


@main.command()
@click.option("--host", default=None, help="Bind address (default GRASP_HOST, 127.0.0.1).")
@click.option("--port", default=None, type=int, help="Port (default GRASP_PORT, 8000).")
def serve(host: str | None, port: int | None) -> None:
    """Run the HTTP service with uvicorn."""
    import uvicorn

    from service.api.app import create_app

    settings = Settings()
    app = create_app(settings)
    uvicorn.run(app, host=host or settings.host, port=port or settings.port, log_level=settings.log_level)


@main.command()
def worker() -> None:
    """Run one job worker in the foreground against GRASP_DATA_DIR (next to, or instead of, embedded workers)."""
    import logging

    from service.jobs.embedded import bundle_loader
    from service.jobs.kinds import JOB_KINDS
    from service.jobs.worker import run_worker

    settings = Settings()
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    run_worker(settings.data_dir / "jobs.sqlite3", JOB_KINDS,
               bundle_factory=bundle_loader(settings.device, str(settings.model_dir) if settings.model_dir else None,
                                             settings.mesh_cache_size, settings.torch_threads))


@main.command()
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write to this file instead of standard output.")
def openapi(out: Path | None) -> None:
    """Print (or write) the OpenAPI document the app serves."""
    from service.api.app import create_app

    text = json.dumps(create_app(Settings()).openapi(), indent=2, sort_keys=True) + "\n"
    if out is None:
        click.echo(text, nl=False)
    else:
        out.write_text(text)
        click.echo(f"wrote {out}")


@main.command("build-assets")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output directory (default models/bodies/standin in the source tree).")
@click.option("--seed", default=None, type=int, help="Seed of the phenotype sampling (default: the shipped one).")
@click.option("--samples", default=None, type=int, help="Adults sampled per gender for the shape space.")
@click.option("--previews/--no-previews", default=True, show_default=True, help="Also render the preview PNGs.")
def build_assets(out: Path | None, seed: int | None, samples: int | None, previews: bool) -> None:
    """Build the free stand-in SMPL-X body and MANO hands from Anny (needs the `assets` extra)."""
    try:
        import anny  # noqa: F401
    except ImportError as exc:
        raise click.ClickException('build-assets needs the assets extra: pip install -e ".[assets]"') from exc
    from service.assets.standin import BuildConfig, build, default_out_dir

    cfg = BuildConfig(out_dir=out or default_out_dir(), previews=previews)
    if seed is not None:
        cfg.seed = seed
    if samples is not None:
        cfg.samples = samples
    build(cfg, log=click.echo)


@main.command("build-bps")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Basis file to write (default models/bps/basis.npz); its model card goes beside it.")
@click.option("--seed", type=int, default=None, help="Seed of the basis (default: the shipped basis's).")
def build_bps(out: Path | None, seed: int | None) -> None:
    """Regenerate the project's BPS basis (4096 points in a 0.15 m ball) and its model card, reproducibly."""
    from service.core.nets import bps

    path = out or bps.DEFAULT_BASIS_PATH
    card = bps.build_basis_file(path, bps.BASIS_SEED if seed is None else seed)
    click.echo(f"wrote {path} (sha256 {card['sha256']})" if "sha256" in card else f"wrote {path}")


@main.group()
def synth() -> None:
    """Training-data synthesis (reaching bodies, grasps)."""


@synth.command("reaches")
@click.option("--count", default=50_000, show_default=True, help="Bodies to make (right reaches and their mirrors).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output folder (shards per split and manifest.json).")
@click.option("--seed", default=0, show_default=True, help="Seed; the same seed and count give the same files.")
@click.option("--time-limit", default=None, type=float, help="Stop starting new batches after this many minutes.")
@click.option("--shard-size", default=8000, show_default=True, help="Records per shard file.")
@click.option("--preview/--no-preview", default=True, show_default=True,
              help="Also render preview.png (random samples by height band).")
def synth_reaches(count: int, out: Path, seed: int, time_limit: float | None, shard_size: int, preview: bool) -> None:
    """Reaching bodies for CReach: batched IK on the stand-in SMPL-X, verified with smplx, mirrored to the left."""
    import sys

    from service.training.synth.reaches import generate, load_split, render_preview

    manifest = generate(count, out, seed=seed, shard_size=shard_size,
                        time_limit_s=None if time_limit is None else time_limit * 60.0,
                        command=" ".join(["grasp-service", *sys.argv[1:]]))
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
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Output folder: grasps_<split>_<k>.npz shards and manifest_<split>.json.")
@click.option("--split", type=click.Choice(["train", "val", "test"]), default="train", show_default=True)
@click.option("--seed", default=0, show_default=True, help="Seed; the same seed and arguments give the same files.")
@click.option("--object-seed", default=0, show_default=True, help="Seed of the procedural object list.")
@click.option("--shard-size", default=4000, show_default=True, help="Grasps per shard file.")
@click.option("--time-limit", default=None, type=float, help="Stop starting new objects after this many minutes.")
def synth_grasps(n_objects: int, per_object: int, out: Path, split: str, seed: int, object_seed: int,
                 shard_size: int, time_limit: float | None) -> None:
    """MANO grasps on procedural objects for CGrasp: pre-shape, approach, close, optimise, check (force closure)."""
    import sys

    import torch
    from tqdm import tqdm

    from service.training.synth.grasps import synthesize_dataset

    torch.set_num_threads(1)
    with tqdm(total=n_objects * per_object, unit="grasp", desc=f"grasps {split}") as bar:
        def on_object(object_id, res) -> None:
            bar.set_postfix_str(f"{object_id}: {len(res.grasps)}/{res.candidates}")
            bar.update(per_object - len(res.grasps))  # the object's share of the total is done

        manifest = synthesize_dataset(out, n_objects, per_object, split=split, seed=seed, object_seed=object_seed,
                                      shard_size=shard_size, command=" ".join(["grasp-service", *sys.argv[1:]]),
                                      progress=lambda n: bar.update(n), on_object=on_object,
                                      time_budget_s=None if time_limit is None else time_limit * 60.0)
    click.echo(f"wrote {manifest['count']} grasps ({split}) from {manifest['n_objects']} objects to {out}; "
               f"acceptance {manifest['acceptance_rate']:.3f}, {manifest['timings']['accepted_per_minute']:.1f} "
               f"grasps/min")


@main.group()
def train() -> None:
    """Train the shipped networks on the project's synthetic data (checkpoint + model card under models/checkpoints)."""


# --- train commands: creach (CReach), cgrasp / refinenet (CGrasp) ---


@train.command("cgrasp")
@click.option("--no-direction", is_flag=True, help="Train the non-controllable baseline (zero direction input, no "
              "direction loss) → cgrasp_baseline.pt.")
@click.option("--data", "data_dir", default="datasets/grasps", show_default=True, help="Synthesised grasp set.")
@click.option("--epochs", default=400, show_default=True, help="At most this many epochs (early stopping decides).")
@click.option("--time-limit", default=20.0, show_default=True, help="Stop after the epoch that passes this (minutes).")
@click.option("--seed", default=4815, show_default=True)
@click.option("--lr", default=1e-3, show_default=True, help="Adam learning rate.")
@click.option("--pen-weight", default=20.0, show_default=True, help="Weight (× λ) of the predicted hand's penetration "
              "term (mean depth of vertices behind the nearest object point's normal, within 2 cm).")
@click.option("--init", "init_from", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Continue from this checkpoint (an earlier run's); the KL warm-up is skipped.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Checkpoint path (default models/checkpoints/cgrasp.pt or cgrasp_baseline.pt); card beside it.")
def train_cgrasp_cmd(no_direction: bool, data_dir: str, epochs: int, time_limit: float, seed: int, lr: float,
                     pen_weight: float, init_from: str | None, out: Path | None) -> None:
    """CGrasp (or its baseline) on the synthetic grasps, rotation-augmented; float16 checkpoint + model card."""
    import sys

    import torch

    from service.training.train.cgrasp import CGraspTrainConfig, train_cgrasp

    torch.set_num_threads(Settings().torch_threads or 1)
    cfg = CGraspTrainConfig(data_dir=data_dir, direction=not no_direction, epochs=epochs, time_limit_min=time_limit,
                            seed=seed, lr=lr, pen_weight=pen_weight, init_from=init_from)
    out = out or Path("models/checkpoints") / ("cgrasp_baseline.pt" if no_direction else "cgrasp.pt")
    res = train_cgrasp(cfg, out, command=" ".join(["grasp-service", *sys.argv[1:]]))
    click.echo(f"wrote {res.checkpoint} and {res.card}: best epoch {res.best_epoch} of {res.epochs_run}, "
               f"{res.wall_s / 60:.1f} min; val direction error {res.best_val['val_dir_err_prior_mean_deg']:.2f}° "
               f"(prior samples), z spread {res.best_val['val_z_spread_fingers_cm']:.2f} cm")


@train.command("refinenet")
@click.option("--data", "data_dir", default="datasets/grasps", show_default=True, help="Synthesised grasp set.")
@click.option("--epochs", default=300, show_default=True, help="At most this many epochs (early stopping decides).")
@click.option("--time-limit", default=12.0, show_default=True, help="Stop after the epoch that passes this (minutes).")
@click.option("--seed", default=4815, show_default=True)
@click.option("--init", "init_from", type=click.Path(dir_okay=False, exists=True), default=None,
              help="Continue from this checkpoint (an earlier run's).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("models/checkpoints/refinenet.pt"),
              show_default=True, help="Checkpoint path; the model card goes beside it.")
def train_refinenet_cmd(data_dir: str, epochs: int, time_limit: float, seed: int, init_from: str | None,
                        out: Path) -> None:
    """RefineNet on perturbed synthetic grasps (refine back to the GT); float16 checkpoint + model card."""
    import sys

    import torch

    from service.training.train.refinenet import RefineNetTrainConfig, train_refinenet

    torch.set_num_threads(Settings().torch_threads or 1)
    cfg = RefineNetTrainConfig(data_dir=data_dir, epochs=epochs, time_limit_min=time_limit, seed=seed,
                               init_from=init_from)
    res = train_refinenet(cfg, out, command=" ".join(["grasp-service", *sys.argv[1:]]))
    click.echo(f"wrote {res.checkpoint} and {res.card}: best epoch {res.best_epoch} of {res.epochs_run}, "
               f"{res.wall_s / 60:.1f} min; val vertex error {res.best_val['val_verr_before_mm']:.1f} mm perturbed → "
               f"{res.best_val['val_verr_after_mm']:.1f} mm refined")


@train.command("cgrasp-preview")
@click.option("--cgrasp", "cgrasp_path", default="models/checkpoints/cgrasp.pt", show_default=True)
@click.option("--refinenet", "refinenet_path", default="models/checkpoints/refinenet.pt", show_default=True,
              help="Refine the samples with this RefineNet ('' for none).")
@click.option("--data", "data_dir", default="datasets/grasps", show_default=True)
@click.option("--split", default="test", show_default=True, help="Objects to show (test: held-out families).")
@click.option("--objects", "n_objects", default=6, show_default=True)
@click.option("--samples", "n_samples", default=2, show_default=True, help="Latents decoded per object.")
@click.option("--seed", default=0, show_default=True)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path),
              default=Path("models/checkpoints/cgrasp_train_preview.png"), show_default=True)
def train_cgrasp_preview(cgrasp_path: str, refinenet_path: str, data_dir: str, split: str, n_objects: int,
                         n_samples: int, seed: int, out: Path) -> None:
    """Preview grid of generated grasps (two views each) on held-out objects, for looking at a trained CGrasp."""
    import torch

    from service.training.train.cgrasp import render_cgrasp_preview

    torch.set_num_threads(Settings().torch_threads or 1)
    res = render_cgrasp_preview(cgrasp_path, out, refinenet_path=refinenet_path or None, data_dir=data_dir,
                                split=split, n_objects=n_objects, n_samples=n_samples, seed=seed)
    for t in res["tiles"]:
        click.echo(f"{t['object']} sample {t['sample']}: direction error {t['direction_error_deg']:.1f}°")
    click.echo(f"wrote {res['png']}")


@train.command("creach")
@click.option("--data", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Dataset folder from `synth reaches` (default datasets/reaches).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Checkpoint to write (default models/checkpoints/creach.pt); the model card goes beside it.")
@click.option("--epochs", default=300, show_default=True, help="Most epochs.")
@click.option("--batch-size", default=256, show_default=True)
@click.option("--lr", default=1e-3, show_default=True)
@click.option("--kl-weight", default=1e-2, show_default=True, help="Weight of the KL term (notes: 5e-4).")
@click.option("--patience", default=14, show_default=True, help="Early stopping: epochs without a better val score.")
@click.option("--time-limit", default=None, type=float, help="Stop before an epoch would end past this many minutes.")
@click.option("--seed", default=3407, show_default=True)
def train_creach_cmd(data: Path | None, out: Path | None, epochs: int, batch_size: int, lr: float, kl_weight: float,
                     patience: int, time_limit: float | None, seed: int) -> None:
    """CReach on the synthetic reaching bodies: the notes' losses, prior-sample validation, early stopping."""
    import sys

    import torch
    from tqdm import tqdm

    from service.core.bundle import CHECKPOINT_DIR
    from service.training.train.creach import DEFAULT_DATA, TrainConfig, train, write_card

    torch.set_num_threads(1)
    data = data or DEFAULT_DATA
    out = out or CHECKPOINT_DIR / "creach.pt"
    cfg = TrainConfig(batch_size=batch_size, lr=lr, max_epochs=epochs, kl_weight=kl_weight, patience=patience,
                      time_limit_min=time_limit, seed=seed)
    result = train(data, out, cfg, log=tqdm.write,
                   epoch_bar=lambda total, epoch: tqdm(total=total, unit="batch", desc=f"epoch {epoch}",
                                                       leave=False, mininterval=5.0))
    card = write_card(out, result, cfg, data, " ".join(["grasp-service", *sys.argv[1:]]))
    v = card["figures"]["validation_prior_network_only"]
    click.echo(f"wrote {out} (best epoch {result.best_epoch} of {result.epochs}, {result.stopped}, "
               f"{result.wall_s / 60:.1f} min): val prior {v['direction_deg']:.2f} deg, {v['wrist_cm']:.2f} cm")


@main.group("eval")
def evaluate() -> None:
    """Measure the paper's metrics of a stage on held-out data and print its tables."""


# --- eval commands: creach, cgrasp, wholebody ---


@evaluate.command("cgrasp")
@click.option("--per-family", default=2, show_default=True, help="Held-out test objects per family.")
@click.option("--centres", default=200, show_default=True, help="k-means centres of the train palm directions.")
@click.option("--samples", default=2, show_default=True, help="Samples per centre per object.")
@click.option("--batch", default=50, show_default=True)
@click.option("--volume-per-object", default=10, show_default=True, help="Grasps per object whose penetration "
              "volume is voxelised (slow).")
@click.option("--seed", default=0, show_default=True)
@click.option("--json-out", type=click.Path(dir_okay=False, path_type=Path), default=None)
@click.option("--heatmap", type=click.Path(dir_okay=False, path_type=Path),
              default=Path("models/checkpoints/cgrasp_contact_heatmap.png"), show_default=True)
@click.option("--preview", type=click.Path(dir_okay=False, path_type=Path),
              default=Path("models/checkpoints/cgrasp_preview.png"), show_default=True)
def eval_cgrasp_cmd(per_family: int, centres: int, samples: int, batch: int, volume_per_object: int, seed: int,
                    json_out: Path | None, heatmap: Path, preview: Path) -> None:
    """CGrasp and the baseline, each with/without the polish, on held-out families: condition accuracy and quality."""
    import sys

    from service.core.bundle import ModelBundle
    from service.training.eval.cgrasp import format_tables, run_eval, save_report

    settings = Settings()
    bundle = ModelBundle.load(device="cpu", model_dir=settings.model_dir, torch_threads=settings.torch_threads)
    report = run_eval(bundle, per_family=per_family, centres=centres, samples=samples, batch=batch, seed=seed,
                      volume_per_object=volume_per_object, heatmap=heatmap, preview=preview)
    report["command"] = " ".join(["grasp-service", *sys.argv[1:]])
    click.echo(format_tables(report))
    click.echo(f"wall time {report['wall_s']:.0f} s")
    if json_out is not None:
        save_report(report, json_out)
        click.echo(f"wrote {json_out}")



@evaluate.command("creach")
@click.option("--data", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Dataset folder with the held-out test split (default datasets/reaches).")
@click.option("--k", "k", default=60, show_default=True, help="k-means centres of heights and of directions: k x k "
              "pairs per arm.")
@click.option("--seed", default=0, show_default=True)
@click.option("--json-out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the results as JSON.")
@click.option("--preview", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also render a PNG grid of corrected bodies across heights.")
@click.option("--card/--no-card", default=True, show_default=True,
              help="Write the figures into models/checkpoints/creach.json when it describes the evaluated file.")
def eval_creach_cmd(data: Path | None, k: int, seed: int, json_out: Path | None, preview: Path | None,
                    card: bool) -> None:
    """CReach on held-out reaches: arm-direction and wrist error, floor, diversity, time; corrected and network-only."""
    import sys

    from tqdm import tqdm

    from service.core.bundle import ModelBundle, network_path
    from service.core.checksums import sha256_file
    from service.training.eval.creach import evaluate, format_table, render_preview, update_card
    from service.training.train.creach import DEFAULT_DATA

    settings = Settings()
    bundle = ModelBundle.load(device="cpu", model_dir=settings.model_dir, torch_threads=settings.torch_threads)
    with tqdm(total=4 * k * k, unit="body", desc="eval creach", mininterval=5.0) as bar:
        results = evaluate(bundle, data or DEFAULT_DATA, k=k, seed=seed, progress=bar.update)
    click.echo(format_table(results))
    if json_out is not None:
        json_out.write_text(json.dumps(results, indent=2) + "\n")
        click.echo(f"wrote {json_out}")
    if preview is not None:
        click.echo(f"wrote {render_preview(bundle, preview, seed=seed)}")
    path, _ = network_path("creach", settings.model_dir, bundle.checkpoint_dir)
    if card and update_card(path.with_suffix(".json"), results, " ".join(["grasp-service", *sys.argv[1:]]),
                            sha256_file(path)):
        click.echo(f"updated {path.with_suffix('.json')}")


@evaluate.command("wholebody")
@click.option("--profile", "profiles", multiple=True, type=click.Choice(["fast", "paper", "flex"]),
              default=("fast", "paper", "flex"), show_default=True, help="Configurations, run side by side.")
@click.option("--configs", default=12, show_default=True, help="Scene configurations (spots) from the procedural set.")
@click.option("--samples", default=2, show_default=True, help="Whole-body samples per configuration.")
@click.option("--seed", default=0, show_default=True)
@click.option("--json-out", type=click.Path(dir_okay=False, path_type=Path), default=None)
@click.option("--preview", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write a preview grid (one tile per configuration and profile) to this PNG.")
@click.option("--refine/--no-refine", default=True, show_default=True, help="RefineNet pass on the guiding hands.")
def eval_wholebody(profiles: tuple[str, ...], configs: int, samples: int, seed: int, json_out: Path | None,
                   preview: Path | None, refine: bool) -> None:
    """Whole-body grasps on procedural scenes (held-out objects, 0.1–1.9 m, right/left alternating): the paper's
    table for each profile, side by side."""
    from service.training.eval.wholebody import format_table, render_grid, run

    results = run(profiles=profiles, n_configs=configs, samples=samples, seed=seed, refine=refine, log=click.echo)
    click.echo(format_table(results))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(results["summary_doc"], indent=1) + "\n")
        click.echo(f"wrote {json_out}")
    if preview is not None:
        click.echo(f"wrote {render_grid(results, preview)}")


@evaluate.command("contact-ceiling")
@click.option("--configs", default=6, show_default=True, help="Scene configurations, as eval wholebody's.")
@click.option("--samples", default=2, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--json-out", type=click.Path(dir_okay=False, path_type=Path), default=None)
def eval_contact_ceiling(configs: int, samples: int, seed: int, json_out: Path | None) -> None:
    """Whole-body contact with the guide picked in hindsight (a body from every CGrasp candidate), and the contact
    ratio at thresholds of 1–5 mm: where DESIGN's 0.3 lies."""
    from service.training.eval.contact_ceiling import contact_ceiling, format_ceiling

    doc = contact_ceiling(n_configs=configs, samples=samples, seed=seed)
    click.echo(format_ceiling(doc))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(doc, indent=1) + "\n")
        click.echo(f"wrote {json_out}")


@main.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("demo-out"),
              show_default=True, help="Folder for result.json, scene.glb and preview.png.")
@click.option("--hand", type=click.Choice(["right", "left"]), default="right", show_default=True)
@click.option("--samples", default=1, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--profile", type=click.Choice(["fast", "paper"]), default="fast", show_default=True)
def demo(out_dir: Path, hand: str, samples: int, seed: int, profile: str) -> None:
    """Run the bundled sample scene (a mug on a shelf unit) end to end without a server."""
    from service.cli.demo import run_demo

    run_demo(out_dir, hand=hand, num_samples=samples, seed=seed, profile=profile, log=click.echo)


@main.group()
def bench() -> None:
    """Benchmarks that print figures and side-by-side ratios."""


@bench.command("grasp")
@click.option("--repeats", default=9, show_default=True)
@click.option("--json-out", type=click.Path(dir_okay=False, path_type=Path), default=None)
def bench_grasp(repeats: int, json_out: Path | None) -> None:
    """POST /v1/grasp: median server time for 1 and 16 grasps, with and without the polish."""
    from service.benchmarks.grasp import format_report, run_bench

    report = run_bench(repeats=repeats)
    click.echo(format_report(report))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report, indent=2) + "\n")
        click.echo(f"wrote {json_out}")


@bench.command("bodies")
@click.option("--repeats", default=100, show_default=True, help="Timed iterations per configuration.")
@click.option("--batch", "batches", multiple=True, type=int, default=(1, 16), show_default=True)
def bench_bodies(repeats: int, batches: tuple[int, ...]) -> None:
    """SMPL-X / MANO forward and forward+backward time per iteration (stand-in assets)."""
    from service.benchmarks.bodies import format_table, run

    click.echo(format_table(run(batches=batches, repeats=repeats)))


@bench.command("reaching-field")
@click.option("--repeats", default=30, show_default=True, help="Timed fields per configuration.")
@click.option("--json-out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the results as JSON.")
@click.option("--preview", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Also render PNG previews of fields on the benchmark scenes into this folder.")
def bench_reaching_field(repeats: int, json_out: Path | None, preview: Path | None) -> None:
    """ReachingField time per field: cached scene vs the reference's rebuild-per-cast, rays vs volumetric."""
    from service.benchmarks.reaching_field import format_table, render_previews, run

    if preview is not None:
        for path in render_previews(preview):
            click.echo(f"wrote {path}")
    results = run(repeats=repeats)
    click.echo(format_table(results))
    if json_out is not None:
        json_out.write_text(json.dumps(results, indent=2) + "\n")


@bench.command("reaching-body")
@click.option("--repeats", default=30, show_default=True, help="Timed requests per configuration.")
@click.option("--json-out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the results as JSON.")
def bench_reaching_body(repeats: int, json_out: Path | None) -> None:
    """POST /v1/reaching-body server time per request: 1 and 16 bodies, with and without the correction."""
    from service.benchmarks.reaching_body import format_table, run

    results = run(repeats=repeats)
    click.echo(format_table(results))
    if json_out is not None:
        json_out.write_text(json.dumps(results, indent=2) + "\n")


@bench.command("load")
@click.option("--url", default="http://127.0.0.1:8000", show_default=True, help="Base URL of a running service.")
@click.option("--clients", default=8, show_default=True, help="Concurrent clients.")
@click.option("--duration", default=60.0, show_default=True, help="Seconds of load.")
@click.option("--max-jobs", default=8, show_default=True, help="Small whole-body jobs, spread over the run.")
@click.option("--json-out", type=click.Path(dir_okay=False, path_type=Path), default=None)
@click.option("--fail-on-error/--no-fail-on-error", default=True, show_default=True,
              help="Exit 1 on any 5xx, transport error, unexpected status or job that did not succeed.")
def bench_load(url: str, clients: int, duration: float, max_jobs: int, json_out: Path | None,
               fail_on_error: bool) -> None:
    """Bounded load test: concurrent clients mixing the service's endpoints and whole-body jobs; latency
    percentiles per kind."""
    from service.benchmarks.load import format_report, run_load

    result = run_load(url, clients=clients, duration_s=duration, max_jobs=max_jobs)
    click.echo(format_report(result))
    if json_out is not None:
        json_out.write_text(json.dumps(result.as_dict(), indent=2) + "\n")
    if fail_on_error and not result.ok:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
