"""Per-key token buckets in Redis, so that every API replica of a distributed deployment takes from one budget.

The same bucket as :class:`~service.api.quotas.TokenBuckets` (``per_minute`` tokens, refilled continuously, a request
takes one), kept as a hash per key and changed by one Lua script on Redis's own clock, so replicas whose clocks
differ still agree. A bucket left alone expires once it would be full again. When Redis cannot be reached the
replica falls back to its own in-process buckets (the budget is then per replica until Redis is back), so that
synchronous routes keep answering while job routes report ``queue_unavailable``.
"""

from __future__ import annotations

import logging

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from service.api.quotas import WINDOW_S, RateDecision, TokenBuckets, bucket_decision

log = logging.getLogger("service.api")

PREFIX = "grasp:rate:"

# KEYS: the bucket. ARGV: capacity, tokens per second. Returns {allowed (1/0), tokens left (string)}.
TAKE = """
local capacity, per_s = tonumber(ARGV[1]), tonumber(ARGV[2])
local t = redis.call('TIME')
local now = tonumber(t[1]) + tonumber(t[2]) / 1e6
local b = redis.call('HMGET', KEYS[1], 'tokens', 'ts')
local tokens, ts = tonumber(b[1]) or capacity, tonumber(b[2]) or now
tokens = math.min(capacity, tokens + math.max(0, now - ts) * per_s)
local allowed = 0
if tokens >= 1 then
  tokens = tokens - 1
  allowed = 1
end
redis.call('HSET', KEYS[1], 'tokens', tostring(tokens), 'ts', tostring(now))
redis.call('EXPIRE', KEYS[1], math.ceil((capacity - tokens) / per_s) + 1)
return {allowed, tostring(tokens)}
"""

CONNECTION_ERRORS = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)


class RedisTokenBuckets:
    """One token bucket per key in the Redis at ``url``, shared by all processes that use it."""

    def __init__(self, url: str, per_minute: int, *, prefix: str = PREFIX, socket_timeout_s: float = 2.0) -> None:
        if per_minute < 1:
            raise ValueError("per_minute must be at least 1")
        self.capacity = float(per_minute)
        self.per_s = per_minute / WINDOW_S
        self.prefix = prefix
        self.client = redis.Redis.from_url(url, socket_timeout=socket_timeout_s, socket_connect_timeout=1.0,
                                           retry=Retry(NoBackoff(), 1))
        self._take = self.client.register_script(TAKE)
        self.fallback = TokenBuckets(per_minute)
        self._unreachable = False

    def hit(self, key: str) -> RateDecision:
        try:
            allowed, tokens = self._take(keys=[self.prefix + key], args=[repr(self.capacity), repr(self.per_s)])
        except CONNECTION_ERRORS as exc:
            if not self._unreachable:
                log.warning("rate limits: Redis unreachable (%s); this replica's own buckets meanwhile", exc)
            self._unreachable = True
            return self.fallback.hit(key)
        if self._unreachable:
            log.info("rate limits: Redis reachable again")
        self._unreachable = False
        return bucket_decision(bool(allowed), float(tokens), self.capacity, self.per_s)

    def close(self) -> None:
        self.client.close()
