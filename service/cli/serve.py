"""Running the service: ``serve`` (HTTP), ``worker`` (a job worker) and ``openapi`` (the document it serves)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from service.cli.output import path_option, write_json


@click.command()
@click.option("--host", default=None, help="Bind address (default GRASP_HOST, 127.0.0.1).")
@click.option("--port", default=None, type=int, help="Port (default GRASP_PORT, 8000).")
def serve(host: str | None, port: int | None) -> None:
    """Run the HTTP service with uvicorn."""
    import uvicorn

    from service.api.app import create_app
    from service.api.request_context import configure_access_log
    from service.settings import Settings

    settings = Settings()
    app = create_app(settings)
    configure_access_log(settings.log_level)  # one JSON line per request, in place of uvicorn's access log
    uvicorn.run(app, host=host or settings.host, port=port or settings.port, log_level=settings.log_level,
                access_log=False, timeout_keep_alive=settings.keep_alive_timeout_s)


@click.command()
def worker() -> None:
    """Run one job worker in the foreground against GRASP_DATA_DIR (next to, or instead of, embedded workers)."""
    import logging

    from service.jobs.worker import run_worker
    from service.runtime import bundle_loader_for
    from service.settings import Settings
    from service.usecases.jobs import JOB_KINDS

    settings = Settings()
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    run_worker(settings.data_dir / "jobs.sqlite3", JOB_KINDS,
               bundle_factory=bundle_loader_for(settings))


@click.command()
@path_option("--out", dir_okay=False, help="Write to this file instead of standard output.")
def openapi(out: Path | None) -> None:
    """Print (or write) the OpenAPI document the app serves."""
    from service.api.app import create_app
    from service.settings import Settings

    doc = create_app(Settings()).openapi()
    if out is None:
        click.echo(json.dumps(doc, indent=2, sort_keys=True) + "\n", nl=False)
    else:
        write_json(out, doc, indent=2, sort_keys=True)
