"""The Celery application the API replicas and the workers share: Redis as broker, one queue, one task name, and
the delivery settings the queue's guarantees rest on (docs/decisions/celery-redis-queue.md).

A message carries only a job id; the job's record in Redis (:mod:`service.jobs.redis_store`) says what to run and
whether it still needs running, so a message delivered twice, late or after the job ended does no harm.
"""

from __future__ import annotations

from celery import Celery

QUEUE = "grasp-jobs"
RUN_JOB = "grasp.run_job"
# Publishing from the API: a few quick tries, then the job waits in the outbox for a sweeper.
PUBLISH_RETRY = {"max_retries": 2, "interval_start": 0.0, "interval_step": 0.2, "interval_max": 0.5}


def celery_app(redis_url: str, *, visibility_timeout_s: float) -> Celery:
    """The Celery app on ``redis_url`` (no result backend: results live in the job records)."""
    app = Celery("grasp", broker=redis_url, set_as_current=False)
    app.conf.update(
        task_default_queue=QUEUE,
        task_serializer="json",
        accept_content=["json"],
        task_ignore_result=True,
        # A message is acknowledged after its job ran; a worker process that dies hands it back at once (prefork),
        # and a worker machine that vanishes leaves it unacknowledged, redelivered after the visibility timeout.
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        broker_transport_options={
            "visibility_timeout": visibility_timeout_s,
            "unacked_restore_interval": max(1, min(10, int(visibility_timeout_s / 3))),
            "unacked_restore_throttle": 1,
            "unacked_mutex_expire": 60,
            "socket_timeout": 10,
            "socket_connect_timeout": 5,
            "socket_keepalive": True,
            "health_check_interval": 10,
        },
        broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,  # a worker waits for Redis, however long it is away
        worker_cancel_long_running_tasks_on_connection_loss=False,
        # Each pool process loads the models before it reports ready (tens of seconds on a cold machine).
        worker_proc_alive_timeout=600,
        worker_enable_remote_control=False,
        worker_send_task_events=False,
        task_send_sent_event=False,
    )
    return app


def publish(app: Celery, job_id: str, *, countdown: float | None = None) -> None:
    """Send the message that runs ``job_id`` (after ``countdown`` seconds); raises when the broker is away."""
    app.send_task(RUN_JOB, args=[job_id], queue=QUEUE, countdown=countdown, retry=True, retry_policy=PUBLISH_RETRY)
