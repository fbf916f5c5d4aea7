"""The ``grasp-service`` command: the ``main`` group and its commands, one module per command group."""

from __future__ import annotations

import click

from service.cli import assets, bench, demo, evaluate, keys, serve, synth, train


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="grasp-service")
def main() -> None:
    """Whole-body grasp synthesis service (CWGrasp)."""


for command in (serve.serve, serve.worker, serve.openapi, assets.build_assets, assets.build_bps,
                assets.build_reach_envelope, synth.synth, train.train, evaluate.evaluate, demo.demo, bench.bench,
                keys.keys):
    main.add_command(command)


if __name__ == "__main__":
    main()
