"""Per-key quotas: a request rate (token bucket), and the compute cap of synchronous endpoints.

The rate limiter sits behind :class:`RateLimiter`: the embedded backend runs one API process, whose in-process
:class:`TokenBuckets` are the whole truth; with the distributed backend (``GRASP_QUEUE=celery``) every replica
takes from the same buckets in Redis (:mod:`service.api.shared_quotas`). The cap on a key's queued and running jobs
lives with the jobs (``JobStore.submit``, the Redis store's submission script), checked atomically with the insert.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from fastapi import Depends, Request

from service.api.auth import Caller, authenticate
from service.core.errors import CoreError
from service.settings import Settings

WINDOW_S = 60.0


@dataclass(frozen=True)
class RateDecision:
    """One request's verdict and what the ``RateLimit-*`` headers say about the key's budget."""

    allowed: bool
    limit: int
    remaining: int
    reset_s: int  # seconds until the bucket is full again
    retry_after_s: int  # seconds until the next request is allowed (0 when allowed)

    def headers(self) -> dict[str, str]:
        out = {"RateLimit-Limit": str(self.limit), "RateLimit-Remaining": str(self.remaining),
               "RateLimit-Reset": str(self.reset_s), "RateLimit-Policy": f"{self.limit};w={int(WINDOW_S)}"}
        if not self.allowed:
            out["Retry-After"] = str(self.retry_after_s)
        return out


class RateLimited(Exception):
    """A key over its request rate (HTTP 429 ``rate_limited``)."""

    def __init__(self, decision: RateDecision) -> None:
        super().__init__(f"over the limit of {decision.limit} requests per minute; retry in "
                         f"{decision.retry_after_s} s")
        self.decision = decision


class RateLimiter(Protocol):
    """Counts one request of ``key`` and says whether it may go on."""

    def hit(self, key: str) -> RateDecision: ...


class TokenBuckets:
    """One token bucket per key in this process: ``per_minute`` tokens, refilled continuously, a request takes one.

    ``clock`` (monotonic seconds) is injectable so that tests need not wait."""

    def __init__(self, per_minute: int, *, clock: Callable[[], float] = time.monotonic) -> None:
        if per_minute < 1:
            raise ValueError("per_minute must be at least 1")
        self.capacity = float(per_minute)
        self.per_s = per_minute / WINDOW_S
        self.clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # key -> (tokens, when)
        self._lock = threading.Lock()

    def hit(self, key: str) -> RateDecision:
        with self._lock:
            now = self.clock()
            tokens, then = self._buckets.get(key, (self.capacity, now))
            tokens = min(self.capacity, tokens + max(0.0, now - then) * self.per_s)
            allowed = tokens >= 1.0
            if allowed:
                tokens -= 1.0
            self._buckets[key] = (tokens, now)
        return bucket_decision(allowed, tokens, self.capacity, self.per_s)


def bucket_decision(allowed: bool, tokens: float, capacity: float, per_s: float) -> RateDecision:
    """The verdict and headers of a token bucket left with ``tokens`` after a request."""
    retry = 0 if allowed else max(1, math.ceil((1.0 - tokens) / per_s))
    return RateDecision(allowed=allowed, limit=int(capacity), remaining=int(tokens),
                        reset_s=math.ceil((capacity - tokens) / per_s), retry_after_s=retry)


def rate_limiter(settings: Settings) -> RateLimiter | None:
    """The deployment's limiter (None when ``GRASP_RATE_LIMIT_PER_MIN`` is 0): in Redis with the celery queue, so
    that all replicas share a key's budget; in this process otherwise."""
    if settings.rate_limit_per_min <= 0:
        return None
    if settings.queue == "celery":
        from service.api.shared_quotas import RedisTokenBuckets

        return RedisTokenBuckets(settings.redis_url, settings.rate_limit_per_min)
    return TokenBuckets(settings.rate_limit_per_min)


def response_headers(request: Request) -> dict[str, str]:
    """Headers a dependency wants on the response, whatever the route returns (added by ``RequestContext``)."""
    if not hasattr(request.state, "response_headers"):
        request.state.response_headers = {}
    return request.state.response_headers


def within_rate(request: Request, caller: Caller | None = Depends(authenticate)) -> Caller | None:
    """The authenticated caller, after taking one request from its key's budget (:class:`RateLimited` when empty)."""
    limiter: RateLimiter | None = request.app.state.rate_limiter
    if caller is None or limiter is None:
        return caller
    decision = limiter.hit(caller.name)
    if not decision.allowed:
        raise RateLimited(decision)
    response_headers(request).update(decision.headers())
    return caller


def check_sync_samples(num_samples: int, settings: Settings, job_path: str) -> None:
    """A synchronous request for more than ``GRASP_MAX_SYNC_SAMPLES`` samples is a 422 naming its job route (more
    than ``GRASP_MAX_SAMPLES`` is the use case's own ``too_many_samples``: no route takes those)."""
    limit = settings.max_sync_samples
    if limit < num_samples <= settings.max_samples:
        raise CoreError(f"num_samples is {num_samples}; a synchronous request takes at most {limit}: submit it as a "
                        f"job with POST {job_path}", field="num_samples", code="too_many_sync_samples",
                        details={"limit": limit, "value": num_samples, "job_route": job_path})
