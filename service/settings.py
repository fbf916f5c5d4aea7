"""The one settings object of the service: every ``GRASP_*`` environment variable, typed and documented."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Service configuration read from ``GRASP_*`` environment variables (and an optional ``.env`` file)."""

    model_config = SettingsConfigDict(env_prefix="GRASP_", env_file=".env", extra="ignore")

    host: str = Field("127.0.0.1", description="Address `grasp-service serve` binds to.")
    port: int = Field(8000, ge=1, le=65535, description="Port `grasp-service serve` listens on.")
    device: str = Field(
        "auto", description="Torch device for networks and optimisation: `auto` (a CUDA GPU when present, else the "
        "CPU), `cpu`, `cuda`, `cuda:0`.")
    model_dir: Path | None = Field(
        None, description="Directory with user-supplied official SMPL-X/MANO files and released checkpoints."
    )
    torch_threads: int = Field(
        1, ge=0, description="Torch intra-op threads per process (0: torch's default). One thread per process is "
        "fastest on a small CPU shared by the API process and the workers.")
    log_level: str = Field("info", description="Log level of the service and uvicorn.")
    data_dir: Path = Field(Path("data"), description="Where job records and results live (`jobs.sqlite3`) with the "
                           "embedded queue, and the disk cache (`cache/`).")
    queue: Literal["embedded", "celery"] = Field(
        "embedded", description="Job backend: `embedded` (SQLite under `GRASP_DATA_DIR`, worker processes of the "
        "service; nothing to install) or `celery` (records in Redis at `GRASP_REDIS_URL`, jobs run by "
        "`grasp-service worker` processes on any machine; any number of API replicas).")
    redis_url: str = Field("redis://127.0.0.1:6379/0", description="Redis of the `celery` queue: broker, job "
                           "records, progress, results and Idempotency-Keys.")
    workers: int = Field(1, ge=0, description="Worker processes the service starts for jobs with the embedded queue "
                         "(0: only external `grasp-service worker` processes run them); with the celery queue, the "
                         "pool processes of one `grasp-service worker` (the API then starts none).")
    queue_limit: int = Field(64, ge=1, description="Most jobs queued or running at once; more get HTTP 429.")
    result_ttl_s: float = Field(86400.0, gt=0, description="Finished jobs and their results are kept this long.")
    job_max_attempts: int = Field(3, ge=1, description="Attempts a job gets when its worker dies before it fails.")
    job_heartbeat_timeout_s: float = Field(
        30.0, gt=0, description="A running job whose worker is silent this long is re-queued.")
    job_visibility_timeout_s: float = Field(
        300.0, gt=0, description="Celery queue: the message of a job whose worker machine vanished is redelivered "
        "after this long (the Redis broker's visibility timeout); an API replica re-queues such a job sooner, after "
        "`GRASP_JOB_HEARTBEAT_TIMEOUT_S`. A job running longer than this gets a harmless duplicate delivery.")

    max_request_bytes: int = Field(
        64 * 1024 * 1024, ge=1024, description="Largest accepted request body; larger bodies get HTTP 413."
    )
    max_mesh_vertices: int = Field(1_000_000, ge=3, description="Most vertices accepted in one mesh (HTTP 413).")
    max_mesh_faces: int = Field(2_000_000, ge=1, description="Most faces accepted in one mesh (HTTP 413).")
    max_mesh_bytes: int = Field(
        48 * 1024 * 1024, ge=64, description="Largest decoded base64 mesh file accepted (HTTP 413)."
    )
    max_samples: int = Field(1024, ge=1, description="Most samples one request may ask for.")
    max_wholebody_samples: int = Field(16, ge=1, description="Most samples (avatars) one whole-body job may ask for.")
    mesh_cache_size: int = Field(
        32, ge=0, description="Receptacle/obstacle meshes kept with their ray and collision structures (LRU)."
    )
    scene_cache_mb: int = Field(
        64, ge=0, description="Most MiB of receptacle scenes (ray scene, grids, exact distances) a process keeps in "
        "memory, besides `GRASP_MESH_CACHE_SIZE` (least recently used go first; the disk cache keeps their grids; 0: "
        "no bound).")
    worker_warm_up: bool = Field(
        True, description="Worker processes run one small whole-body job before they take jobs, so that the first "
        "job finds networks, body models and compiled kernels ready.")
    api_preload: bool = Field(
        False, description="The API process loads what its synchronous inference needs (torch, the hand model, the "
        "grasp polish's compiled kernels) before it answers `/readyz`, instead of on the first request that needs it "
        "(`/v1/grasp`, `/v1/reaching-body`, a job's scene files, `/v1/models`): that request is then not slower than "
        "the next, at the price of the resident memory torch takes in a process that may only ever serve jobs.")
    disk_cache_mb: int = Field(
        2048, ge=0, description="Most MiB of built receptacle grids and prepared objects kept under "
        "`GRASP_DATA_DIR/cache` for restarts and other workers (least recently used go first; 0: none kept).")

    api_keys: str | None = Field(
        None, description="API keys for development, `name:key` pairs separated by commas; setting it (or "
        "`GRASP_API_KEYS_FILE`) turns keys on: every `/v1` route then needs one. Never log or commit it.")
    api_keys_file: Path | None = Field(
        None, description="File of API keys for production, one `name sha256-hex-of-key` per line (`grasp-service "
        "keys new NAME` prints one); `#` starts a comment. Read at startup.")
    metrics_public: bool = Field(
        False, description="Serve `/metrics` without a key even when keys are on (a scraper on a private network); "
        "`/healthz` and `/readyz` are always open.")
    rate_limit_per_min: int = Field(
        600, ge=0, description="Requests a key may make per minute (token bucket, bursts up to the same number; "
        "0: no limit); more get HTTP 429 `rate_limited`. Only with keys on; shared by all replicas (in Redis) with the "
        "celery queue.")
    max_jobs_per_key: int = Field(
        16, ge=0, description="Jobs one key may have queued or running at once (0: no cap); more get HTTP 429 "
        "`quota_exceeded`. Only with keys on; counted across all replicas with the celery queue.")
    max_sync_samples: int = Field(
        64, ge=1, description="Most `num_samples` of a synchronous `/v1/grasp` or `/v1/reaching-body` request; "
        "larger ones are a 422 `too_many_sync_samples` that points to their job route (up to `GRASP_MAX_SAMPLES`).")
    body_timeout_s: float = Field(
        30.0, gt=0, description="A request body must arrive within this many seconds of the request's start; "
        "slower uploads get HTTP 408 and the connection is closed.")
    keep_alive_timeout_s: float = Field(
        5.0, gt=0, description="An idle keep-alive connection is closed after this many seconds (uvicorn).")

