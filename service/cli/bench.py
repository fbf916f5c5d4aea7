"""``bench``: timings of the service's endpoints and stages, and a bounded load test against a running service."""

from __future__ import annotations

from pathlib import Path

import click

from service.cli.output import command_line, path_option, write_json


@click.group()
def bench() -> None:
    """Benchmarks that print figures and side-by-side ratios."""


@bench.command("grasp")
@click.option("--repeats", default=9, show_default=True)
@path_option("--json-out", dir_okay=False)
def bench_grasp(repeats: int, json_out: Path | None) -> None:
    """POST /v1/grasp: median server time for 1 and 16 grasps, with and without the polish."""
    from service.benchmarks.grasp import format_report, run_bench

    report = run_bench(repeats=repeats)
    click.echo(format_report(report))
    if json_out is not None:
        write_json(json_out, report, indent=2)


@bench.command("bodies")
@click.option("--repeats", default=100, show_default=True, help="Timed iterations per configuration.")
@click.option("--batch", "batches", multiple=True, type=int, default=(1, 16), show_default=True)
def bench_bodies(repeats: int, batches: tuple[int, ...]) -> None:
    """SMPL-X / MANO forward and forward+backward time per iteration (stand-in assets)."""
    from service.benchmarks.bodies import format_table, run

    click.echo(format_table(run(batches=batches, repeats=repeats)))


@bench.command("reaching-field")
@click.option("--repeats", default=30, show_default=True, help="Timed fields per configuration.")
@path_option("--json-out", dir_okay=False, help="Also write the results as JSON.")
@path_option("--preview", file_okay=False,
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
        write_json(json_out, results, indent=2, announce=False)


@bench.command("reaching-body")
@click.option("--repeats", default=30, show_default=True, help="Timed requests per configuration.")
@path_option("--json-out", dir_okay=False, help="Also write the results as JSON.")
def bench_reaching_body(repeats: int, json_out: Path | None) -> None:
    """POST /v1/reaching-body server time per request: 1 and 16 bodies, with and without the correction."""
    from service.benchmarks.reaching_body import format_table, run

    results = run(repeats=repeats)
    click.echo(format_table(results))
    if json_out is not None:
        write_json(json_out, results, indent=2, announce=False)


@bench.command("load")
@click.option("--url", default="http://127.0.0.1:8000", show_default=True, help="Base URL of a running service.")
@click.option("--clients", default=8, show_default=True, help="Concurrent clients.")
@click.option("--duration", default=60.0, show_default=True, help="Seconds of load.")
@click.option("--max-jobs", default=8, show_default=True, help="Small whole-body jobs, spread over the run.")
@path_option("--json-out", dir_okay=False)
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
        write_json(json_out, result.as_dict(), indent=2, announce=False)
    if fail_on_error and not result.ok:
        raise SystemExit(1)


@bench.command("cold")
@click.option("--tree", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Benchmark the service of this checkout (default: this one), e.g. for before/after figures.")
@click.option("--repeats", default=2, show_default=True, help="Repeated jobs per scene after its first.")
@click.option("--jobs", default=50, show_default=True, help="Jobs the restarted service runs before memory is read.")
@click.option("--scene", "names", multiple=True, help="Only these scenes (default: all).")
@path_option("--json-out", dir_okay=False, help="Also write the results as JSON.")
def bench_cold(tree: Path | None, repeats: int, jobs: int, names: tuple[str, ...], json_out: Path | None) -> None:
    """Whole-body jobs on never-seen receptacles (1k-50k faces), again, and after a restart: wall time, stages,
    API and worker memory, against a real service with one worker."""
    from service.benchmarks.cold import format_table, run
    from service.core.paths import REPO_ROOT

    report = run(tree or REPO_ROOT, repeats=repeats, jobs=jobs, names=names, log=click.echo)
    click.echo(format_table(report))
    if json_out is not None:
        write_json(json_out, report, indent=2, announce=False)


@bench.command("api-start")
@click.option("--tree", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Benchmark the service of this checkout (default: this one).")
@click.option("--rounds", default=2, show_default=True, help="Starts in each mode (alternating).")
@path_option("--json-out", dir_okay=False, help="Also write the results as JSON.")
def bench_api_start(tree: Path | None, rounds: int, json_out: Path | None) -> None:
    """A fresh API process (no workers): its start and memory, and its first synchronous /v1/grasp and
    /v1/reaching-body requests, with the inference side loaded on first use and with GRASP_API_PRELOAD=true."""
    from service.benchmarks.api_start import format_table, run
    from service.core.paths import REPO_ROOT

    report = run(tree or REPO_ROOT, rounds=rounds, log=click.echo)
    click.echo(format_table(report))
    if json_out is not None:
        write_json(json_out, report, indent=2, announce=False)


@bench.command("jobs")
@click.option("--url", default="http://127.0.0.1:8000", show_default=True, help="Base URL of a running service.")
@click.option("--jobs", "n_jobs", default=12, show_default=True, help="Whole-body jobs in each burst.")
@click.option("--redis-url", default=None, help="The service's Redis (GRASP_REDIS_URL): Redis commands per job, and "
              "needed to start workers.")
@click.option("--workers", "worker_counts", default="", help="Worker counts to start and measure in turn, e.g. 1,2 "
              "(Celery queue; the service itself runs none). Empty: measure the workers already running.")
@click.option("--rounds", default=1, show_default=True, help="Times each worker count is measured, alternating.")
@path_option("--json-out", dir_okay=False)
@path_option("--log-dir", file_okay=False, help="Keep the started workers' logs here.")
def bench_jobs(url: str, n_jobs: int, redis_url: str | None, worker_counts: str, rounds: int, json_out: Path | None,
               log_dir: Path | None) -> None:
    """Whole-body jobs per minute, p50/p95 job latency and queueing delay under a burst (and Redis commands per
    job), for each number of worker processes."""
    from service.benchmarks.jobs import format_report, run_jobs_bench

    counts = tuple(int(c) for c in worker_counts.split(",") if c.strip())
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
    results = run_jobs_bench(url, jobs=n_jobs, redis_url=redis_url, worker_counts=counts, rounds=rounds,
                             log_dir=str(log_dir) if log_dir else None)
    click.echo(format_report(results))
    if json_out is not None:
        write_json(json_out, {"command": command_line(), "results": [r.as_dict() for r in results]}, indent=2,
                   announce=False)
