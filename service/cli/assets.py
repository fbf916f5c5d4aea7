"""Building the shipped assets: the stand-in bodies and hands (``build-assets``) and the BPS basis (``build-bps``)."""

from __future__ import annotations

from pathlib import Path

import click

from service.cli.output import path_option
from service.core.paths import BPS_BASIS_PATH, REACH_ENVELOPE_PATH, REACHES_DIR, STANDIN_DIR


@click.command("build-assets")
@path_option("--out", default=STANDIN_DIR, file_okay=False, help="Output directory.")
@click.option("--seed", default=None, type=int, help="Seed of the phenotype sampling (default: the shipped one).")
@click.option("--samples", default=None, type=int, help="Adults sampled per gender for the shape space.")
@click.option("--previews/--no-previews", default=True, show_default=True, help="Also render the preview PNGs.")
def build_assets(out: Path, seed: int | None, samples: int | None, previews: bool) -> None:
    """Build the free stand-in SMPL-X body and MANO hands from Anny (needs the `assets` extra)."""
    try:
        import anny  # noqa: F401
    except ImportError as exc:
        raise click.ClickException('build-assets needs the assets extra: pip install -e ".[assets]"') from exc
    from service.assets.standin import BuildConfig, build

    cfg = BuildConfig(out_dir=out, previews=previews)
    if seed is not None:
        cfg.seed = seed
    if samples is not None:
        cfg.samples = samples
    build(cfg, log=click.echo)


@click.command("build-bps")
@path_option("--out", default=BPS_BASIS_PATH, dir_okay=False,
             help="Basis file to write; its model card goes beside it.")
@click.option("--seed", type=int, default=None, help="Seed of the basis (default: the shipped basis's).")
def build_bps(out: Path, seed: int | None) -> None:
    """Regenerate the project's BPS basis (4096 points in a 0.15 m ball) and its model card, reproducibly."""
    from service.core.nets import bps

    card = bps.build_basis_file(out, bps.BASIS_SEED if seed is None else seed)
    click.echo(f"wrote {out} (sha256 {card['sha256']})" if "sha256" in card else f"wrote {out}")


@click.command("build-reach-envelope")
@path_option("--data", default=REACHES_DIR, file_okay=False, help="The reach data set (grasp-service synth reaches).")
@path_option("--out", default=REACH_ENVELOPE_PATH, dir_okay=False,
             help="Envelope file to write; its model card goes beside it.")
@click.option("--records", default=6000, show_default=True, help="Reaches kept in the envelope.")
@click.option("--seed", default=0, show_default=True)
def build_reach_envelope(data: Path, out: Path, records: int, seed: int) -> None:
    """Build the reach envelope the ReachingField's standing-place stage reads: where balanced bodies of the reach
    data set stand, by wrist height and arm elevation, in units of their height."""
    from service.training.reach_envelope import build_envelope

    card = build_envelope(data, out, records=records, seed=seed, log=click.echo)
    click.echo(f"sha256 {card['sha256']}")
