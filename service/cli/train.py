"""``train``: the shipped networks (CGrasp, its baseline, RefineNet, CReach) on the project's synthetic data."""

from __future__ import annotations

from pathlib import Path

import click

from service.cli.compute import set_torch_threads
from service.cli.output import command_line, path_option
from service.core.paths import CHECKPOINT_DIR, GRASPS_DIR, REACHES_DIR


@click.group()
def train() -> None:
    """Train the shipped networks on the project's synthetic data (checkpoint + model card under models/checkpoints)."""


@train.command("cgrasp")
@click.option("--no-direction", is_flag=True, help="Train the non-controllable baseline (zero direction input, no "
              "direction loss) → cgrasp_baseline.pt.")
@path_option("--data", "data_dir", default=GRASPS_DIR, path_type=str, help="Synthesised grasp set.")
@path_option("--val-data", "val_data_dir", path_type=str, file_okay=False, exists=True,
             help="Take the validation split from this set (default: the --data set's own; a set made in shards, "
             "such as datasets/grasps_v2, has none).")
@click.option("--epochs", default=400, show_default=True, help="At most this many epochs (early stopping decides).")
@click.option("--time-limit", default=20.0, show_default=True, help="Stop after the epoch that passes this (minutes).")
@click.option("--seed", default=4815, show_default=True)
@click.option("--lr", default=1e-3, show_default=True, help="Adam learning rate.")
@click.option("--pen-weight", default=20.0, show_default=True, help="Weight (× λ) of the predicted hand's penetration "
              "term (mean depth of vertices behind the nearest object point's normal, within 2 cm).")
@path_option("--init", "init_from", path_type=str, dir_okay=False, exists=True,
             help="Continue from this checkpoint (an earlier run's); the KL warm-up is skipped.")
@path_option("--out", dir_okay=False,
             help="Checkpoint path (default models/checkpoints/cgrasp.pt or cgrasp_baseline.pt); card beside it.")
def train_cgrasp_cmd(no_direction: bool, data_dir: str, val_data_dir: str | None, epochs: int, time_limit: float,
                     seed: int, lr: float, pen_weight: float, init_from: str | None, out: Path | None) -> None:
    """CGrasp (or its baseline) on the synthetic grasps, rotation-augmented; float16 checkpoint + model card."""
    from service.training.train.cgrasp import CGraspTrainConfig, train_cgrasp

    set_torch_threads()
    cfg = CGraspTrainConfig(data_dir=data_dir, val_data_dir=val_data_dir, direction=not no_direction, epochs=epochs,
                            time_limit_min=time_limit, seed=seed, lr=lr, pen_weight=pen_weight, init_from=init_from)
    out = out or CHECKPOINT_DIR / ("cgrasp_baseline.pt" if no_direction else "cgrasp.pt")
    res = train_cgrasp(cfg, out, command=command_line())
    click.echo(f"wrote {res.checkpoint} and {res.card}: best epoch {res.best_epoch} of {res.epochs_run}, "
               f"{res.wall_s / 60:.1f} min; val direction error {res.best_val['val_dir_err_prior_mean_deg']:.2f}° "
               f"(prior samples), z spread {res.best_val['val_z_spread_fingers_cm']:.2f} cm")


@train.command("refinenet")
@path_option("--data", "data_dir", default=GRASPS_DIR, path_type=str, help="Synthesised grasp set.")
@path_option("--val-data", "val_data_dir", path_type=str, file_okay=False, exists=True,
             help="Take the validation split from this set (default: the --data set's own; a set made in shards, "
             "such as datasets/grasps_v2, has none).")
@click.option("--epochs", default=300, show_default=True, help="At most this many epochs (early stopping decides).")
@click.option("--time-limit", default=12.0, show_default=True, help="Stop after the epoch that passes this (minutes).")
@click.option("--seed", default=4815, show_default=True)
@path_option("--init", "init_from", path_type=str, dir_okay=False, exists=True,
             help="Continue from this checkpoint (an earlier run's).")
@path_option("--out", default=CHECKPOINT_DIR / "refinenet.pt", dir_okay=False,
             help="Checkpoint path; the model card goes beside it.")
def train_refinenet_cmd(data_dir: str, val_data_dir: str | None, epochs: int, time_limit: float, seed: int,
                        init_from: str | None, out: Path) -> None:
    """RefineNet on perturbed synthetic grasps (refine back to the GT); float16 checkpoint + model card."""
    from service.training.train.refinenet import RefineNetTrainConfig, train_refinenet

    set_torch_threads()
    cfg = RefineNetTrainConfig(data_dir=data_dir, val_data_dir=val_data_dir, epochs=epochs,
                               time_limit_min=time_limit, seed=seed, init_from=init_from)
    res = train_refinenet(cfg, out, command=command_line())
    click.echo(f"wrote {res.checkpoint} and {res.card}: best epoch {res.best_epoch} of {res.epochs_run}, "
               f"{res.wall_s / 60:.1f} min; val vertex error {res.best_val['val_verr_before_mm']:.1f} mm perturbed → "
               f"{res.best_val['val_verr_after_mm']:.1f} mm refined")


@train.command("cgrasp-preview")
@path_option("--cgrasp", "cgrasp_path", default=CHECKPOINT_DIR / "cgrasp.pt", path_type=str)
@path_option("--refinenet", "refinenet_path", default=CHECKPOINT_DIR / "refinenet.pt", path_type=str,
             help="Refine the samples with this RefineNet ('' for none).")
@path_option("--data", "data_dir", default=GRASPS_DIR, path_type=str)
@click.option("--split", default="test", show_default=True, help="Objects to show (test: held-out families).")
@click.option("--objects", "n_objects", default=6, show_default=True)
@click.option("--samples", "n_samples", default=2, show_default=True, help="Latents decoded per object.")
@click.option("--seed", default=0, show_default=True)
@path_option("--out", default=CHECKPOINT_DIR / "cgrasp_train_preview.png", dir_okay=False)
def train_cgrasp_preview(cgrasp_path: str, refinenet_path: str, data_dir: str, split: str, n_objects: int,
                         n_samples: int, seed: int, out: Path) -> None:
    """Preview grid of generated grasps (two views each) on held-out objects, for looking at a trained CGrasp."""
    from service.training.train.cgrasp import render_cgrasp_preview

    set_torch_threads()
    res = render_cgrasp_preview(cgrasp_path, out, refinenet_path=refinenet_path or None, data_dir=data_dir,
                                split=split, n_objects=n_objects, n_samples=n_samples, seed=seed)
    for t in res["tiles"]:
        click.echo(f"{t['object']} sample {t['sample']}: direction error {t['direction_error_deg']:.1f}°")
    click.echo(f"wrote {res['png']}")


@train.command("creach")
@path_option("--data", default=REACHES_DIR, file_okay=False, help="Dataset folder from `synth reaches`.")
@path_option("--out", default=CHECKPOINT_DIR / "creach.pt", dir_okay=False,
             help="Checkpoint to write; the model card goes beside it.")
@click.option("--epochs", default=300, show_default=True, help="Most epochs.")
@click.option("--batch-size", default=256, show_default=True)
@click.option("--lr", default=1e-3, show_default=True)
@click.option("--kl-weight", default=1e-2, show_default=True, help="Weight of the KL term (notes: 5e-4).")
@click.option("--patience", default=14, show_default=True, help="Early stopping: epochs without a better val score.")
@click.option("--time-limit", default=None, type=float, help="Stop before an epoch would end past this many minutes.")
@click.option("--seed", default=3407, show_default=True)
@click.option("--max-lean", "max_lean", default=None, type=float,
              help="Only records whose trunk leans at most this many degrees from the vertical.")
@click.option("--min-com-margin", default=None, type=float,
              help="Only records whose centre of mass lies at least this many metres inside their support.")
def train_creach_cmd(data: Path, out: Path, epochs: int, batch_size: int, lr: float, kl_weight: float,
                     patience: int, time_limit: float | None, seed: int, max_lean: float | None,
                     min_com_margin: float | None) -> None:
    """CReach on the synthetic reaching bodies: the notes' losses, prior-sample validation, early stopping."""
    from tqdm import tqdm

    from service.training.train.creach import CReachTrainConfig, train, write_card

    set_torch_threads(1)
    cfg = CReachTrainConfig(batch_size=batch_size, lr=lr, max_epochs=epochs, kl_weight=kl_weight, patience=patience,
                            time_limit_min=time_limit, seed=seed, max_lean_deg=max_lean,
                            min_com_margin_m=min_com_margin)
    result = train(data, out, cfg, log=tqdm.write,
                   epoch_bar=lambda total, epoch: tqdm(total=total, unit="batch", desc=f"epoch {epoch}",
                                                       leave=False, mininterval=5.0))
    card = write_card(out, result, cfg, data, command_line())
    v = card["figures"]["validation_prior_network_only"]
    click.echo(f"wrote {out} (best epoch {result.best_epoch} of {result.epochs}, {result.stopped}, "
               f"{result.wall_s / 60:.1f} min): val prior {v['direction_deg']:.2f} deg, {v['wrist_cm']:.2f} cm")
