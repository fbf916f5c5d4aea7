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
@click.option("--concurrency", type=int, default=None,
              help="Celery queue: pool processes, each with its own models (default GRASP_WORKERS, 1).")
@click.option("--kinds", "kinds_spec", default="service.usecases.jobs:JOB_KINDS", show_default=True, hidden=True,
              help="module:NAME of the {kind: 'module:function'} registry to serve (the tests' own kinds).")
@click.option("--alive", is_flag=True, help="Celery queue: only check that a worker process of this host beat in "
              "Redis in the last 15 s (exit 0) or not (exit 1); a container health check.")
def worker(concurrency: int | None, kinds_spec: str, alive: bool) -> None:
    """Run a job worker in the foreground: with GRASP_QUEUE=celery a Celery worker on GRASP_REDIS_URL (on any
    machine; SIGTERM lets running jobs finish), else one worker on GRASP_DATA_DIR next to the embedded ones."""
    import importlib
    import logging

    from service.settings import Settings

    settings = Settings()
    if alive:
        from service.jobs.celery_worker import worker_alive_here

        raise SystemExit(0 if settings.queue == "celery" and worker_alive_here(settings.redis_url) else 1)
    from service.runtime import bundle_loader_for

    module, _, name = kinds_spec.partition(":")
    kinds = getattr(importlib.import_module(module), name)
    # the service's own job kinds get the whole-body warm-up (GRASP_WORKER_WARM_UP); the tests' kinds do not
    factory = bundle_loader_for(settings, wholebody=kinds_spec == "service.usecases.jobs:JOB_KINDS")
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if settings.queue == "celery":
        from service.jobs.celery_worker import WorkerConfig, run_celery_worker

        config = WorkerConfig(settings.redis_url, kinds, factory, max_attempts=settings.job_max_attempts,
                              result_ttl_s=settings.result_ttl_s, heartbeat_timeout_s=settings.job_heartbeat_timeout_s,
                              visibility_timeout_s=settings.job_visibility_timeout_s)
        run_celery_worker(config, concurrency=concurrency or settings.workers or 1, loglevel=settings.log_level)
        return
    from service.jobs.worker import run_worker

    run_worker(settings.data_dir / "jobs.sqlite3", kinds, bundle_factory=factory)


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
