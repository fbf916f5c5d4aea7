"""The job state machine in Redis: one Lua script per transition, so each runs atomically on the server.

Keys (``P`` is the prefix, ``grasp:``): ``P job:<id>`` (hash: the record, the request among its fields),
``P result:<id>`` (the result JSON, stored once), ``P idem:<owner>:<key>`` (an Idempotency-Key's job),
``P queued`` (set), ``P running`` (sorted by last heartbeat), ``P finished:<status>`` (sorted by finish time),
``P index`` and ``P owner:<owner>`` (sorted by submission order, for listings), ``P outbox`` (jobs that need a Celery
message published, sorted by when: a submission whose publisher died, a job taken back from a dead worker),
``P durations:<kind>`` (recent run times), ``P active:<owner>`` (an owner's jobs that may still be queued or
running, for the per-key cap; checked and trimmed on each submission), ``P seq``. Scripts name keys from the
prefix, so they need one Redis (or a primary with replicas), not Redis Cluster.
"""

from __future__ import annotations

# Shared by the scripts that end a job: status, error, progress, the indexes, and the records' expiry.
FINALIZE = """
local function finalize(P, id, status, err, progress, now, now_iso, ttl)
  local k = P .. 'job:' .. id
  redis.call('HSET', k, 'status', status, 'error', err, 'progress', progress, 'finished_at', now_iso,
             'finished_ts', now)
  redis.call('HDEL', k, 'worker', 'worker_host', 'worker_pid', 'heartbeat')
  redis.call('HINCRBY', k, 'version', 1)
  redis.call('SREM', P .. 'queued', id)
  redis.call('ZREM', P .. 'running', id)
  redis.call('ZREM', P .. 'outbox', id)
  redis.call('ZADD', P .. 'finished:' .. status, now, id)
  local keep = math.ceil(ttl) + 300  -- a backstop: the sweeper deletes finished jobs at their TTL
  redis.call('EXPIRE', k, keep)
  redis.call('EXPIRE', P .. 'result:' .. id, keep)
  local idem = redis.call('HGET', k, 'idempotency_key')
  if idem and idem ~= '' then
    redis.call('EXPIRE', P .. 'idem:' .. redis.call('HGET', k, 'owner') .. ':' .. idem, keep)
  end
end

-- A job whose worker is gone: cancelled if that was asked, failed once its attempts are spent, else nil.
-- The job's own bound (fixed when it was submitted) wins over the caller's.
local function settle_dead(P, id, reason, max_attempts, now, now_iso, ttl)
  local k = P .. 'job:' .. id
  local attempts = tonumber(redis.call('HGET', k, 'attempts'))
  max_attempts = tonumber(redis.call('HGET', k, 'max_attempts') or max_attempts)
  if redis.call('HGET', k, 'cancel_requested') == '1' then
    finalize(P, id, 'cancelled', '', cjson.encode({stage='cancelled', iteration=0, total=0, fraction=0}),
             now, now_iso, ttl)
    return 'cancelled'
  end
  if attempts >= max_attempts then
    local err = cjson.encode({code='worker_died',
                              message=reason .. '; gave up after ' .. attempts .. ' attempts'})
    finalize(P, id, 'failed', err, cjson.encode({stage='failed', iteration=0, total=0, fraction=0}),
             now, now_iso, ttl)
    return 'failed'
  end
  return nil
end
"""

# ARGV: prefix, id, kind, request, request_hash, idempotency_key ('' none), owner, progress, now_iso, now,
# queue_limit, outbox_due_ms, max_attempts, owner_limit (0: none). Returns
# {'created'|'existing'|'conflict'|'full'|'quota', id or depth or the owner's active jobs}.
SUBMIT = """
local P, id, kind, request, digest, idem, owner = ARGV[1], ARGV[2], ARGV[3], ARGV[4], ARGV[5], ARGV[6], ARGV[7]
local progress, now_iso, now, limit, due = ARGV[8], ARGV[9], ARGV[10], tonumber(ARGV[11]), ARGV[12]
local max_attempts, owner_limit = ARGV[13], tonumber(ARGV[14])
local ak = P .. 'active:' .. owner
local ik = P .. 'idem:' .. owner .. ':' .. idem
if idem ~= '' then
  local existing = redis.call('GET', ik)
  if existing then
    local h = redis.call('HGET', P .. 'job:' .. existing, 'request_hash')
    if h then
      if h ~= digest then return {'conflict', existing} end
      return {'existing', existing}
    end
    redis.call('DEL', ik)
  end
end
if owner_limit > 0 then
  local active = 0
  for _, jid in ipairs(redis.call('SMEMBERS', ak)) do
    local st = redis.call('HGET', P .. 'job:' .. jid, 'status')
    if st == 'queued' or st == 'running' then active = active + 1 else redis.call('SREM', ak, jid) end
  end
  if active >= owner_limit then return {'quota', tostring(active)} end
end
local depth = redis.call('SCARD', P .. 'queued') + redis.call('ZCARD', P .. 'running')
if depth >= limit then return {'full', tostring(depth)} end
local seq = redis.call('INCR', P .. 'seq')
redis.call('HSET', P .. 'job:' .. id, 'kind', kind, 'status', 'queued', 'request', request, 'request_hash', digest,
           'idempotency_key', idem, 'owner', owner, 'progress', progress, 'attempts', 0, 'cancel_requested', 0,
           'created_at', now_iso, 'created_ts', now, 'version', 0, 'seq', seq, 'max_attempts', max_attempts)
redis.call('SADD', P .. 'queued', id)
redis.call('ZADD', P .. 'index', seq, id)
redis.call('ZADD', P .. 'owner:' .. owner, seq, id)
if idem ~= '' then redis.call('SET', ik, id) end
if owner_limit > 0 then redis.call('SADD', ak, id) end
redis.call('ZADD', P .. 'outbox', due, id)
return {'created', id}
"""

# ARGV: prefix, id, worker, worker_host, worker_pid, now, now_iso, stale_after_s, max_attempts, ttl, progress,
# dead_holder (the name of a holder known dead, or ''). Returns {'claimed', attempt} or {'busy'|'final'|'missing'}.
CLAIM = FINALIZE + """
local P, id, worker, host, pid = ARGV[1], ARGV[2], ARGV[3], ARGV[4], ARGV[5]
local now, now_iso, stale_after = tonumber(ARGV[6]), ARGV[7], tonumber(ARGV[8])
local max_attempts, ttl, progress, dead_holder = tonumber(ARGV[9]), tonumber(ARGV[10]), ARGV[11], ARGV[12]
local k = P .. 'job:' .. id
local status = redis.call('HGET', k, 'status')
if not status then return {'missing'} end
if status ~= 'queued' and status ~= 'running' then return {'final'} end
if status == 'running' then
  local holder = redis.call('HGET', k, 'worker') or ''
  local beat = tonumber(redis.call('HGET', k, 'heartbeat') or '0')
  local dead = dead_holder ~= '' and holder == dead_holder
  if not dead and now - beat <= stale_after then return {'busy'} end
  local reason = 'worker ' .. holder .. ' died'
  if not dead then reason = 'worker ' .. holder .. ' sent no heartbeat for ' .. math.floor(now - beat) .. ' s' end
  if settle_dead(P, id, reason, max_attempts, now, now_iso, ttl) then return {'final'} end
end
local attempt = redis.call('HINCRBY', k, 'attempts', 1)
redis.call('HSET', k, 'status', 'running', 'worker', worker, 'worker_host', host, 'worker_pid', pid,
           'heartbeat', now, 'started_at', now_iso, 'started_ts', now, 'progress', progress)
redis.call('HINCRBY', k, 'version', 1)
redis.call('SREM', P .. 'queued', id)
redis.call('ZADD', P .. 'running', now, id)
redis.call('ZREM', P .. 'outbox', id)
return {'claimed', tostring(attempt)}
"""

# ARGV: prefix, id, worker, now, progress ('' for a heartbeat only). Returns {still this worker's (0/1), cancel (0/1)}.
PROGRESS = """
local P, id, worker, now, progress = ARGV[1], ARGV[2], ARGV[3], ARGV[4], ARGV[5]
local k = P .. 'job:' .. id
local fields = redis.call('HMGET', k, 'status', 'worker', 'cancel_requested')
local cancel = (fields[3] == '1') and 1 or 0
if fields[1] ~= 'running' or fields[2] ~= worker then return {0, cancel} end
redis.call('HSET', k, 'heartbeat', now)
redis.call('ZADD', P .. 'running', now, id)
if progress ~= '' then
  redis.call('HSET', k, 'progress', progress)
  redis.call('HINCRBY', k, 'version', 1)
end
return {1, cancel}
"""

# ARGV: prefix, id, worker, status, result ('' none), error ('' none), progress, now, now_iso, ttl.
# Returns 1, or 0 when the job is no longer this worker's.
FINISH = FINALIZE + """
local P, id, worker, status, result, err, progress = ARGV[1], ARGV[2], ARGV[3], ARGV[4], ARGV[5], ARGV[6], ARGV[7]
local now, now_iso, ttl = tonumber(ARGV[8]), ARGV[9], tonumber(ARGV[10])
local k = P .. 'job:' .. id
local fields = redis.call('HMGET', k, 'status', 'worker', 'kind', 'started_ts')
if fields[1] ~= 'running' or fields[2] ~= worker then return 0 end
if result ~= '' then redis.call('SET', P .. 'result:' .. id, result) end
finalize(P, id, status, err, progress, now, now_iso, ttl)
if status == 'succeeded' and fields[4] then
  local d = P .. 'durations:' .. fields[3]
  redis.call('LPUSH', d, tostring(now - tonumber(fields[4])))
  redis.call('LTRIM', d, 0, 199)
end
return 1
"""

# ARGV: prefix, id, owner ('' with check '0': anyone's), check_owner ('1'/'0'), now, now_iso, ttl.
# Returns 'cancelled' (it was queued), 'flagged' (running: stops at its next iteration), 'final' or 'missing'.
CANCEL = FINALIZE + """
local P, id, owner, check_owner = ARGV[1], ARGV[2], ARGV[3], ARGV[4]
local now, now_iso, ttl = tonumber(ARGV[5]), ARGV[6], tonumber(ARGV[7])
local k = P .. 'job:' .. id
local fields = redis.call('HMGET', k, 'status', 'owner')
if not fields[1] or (check_owner == '1' and fields[2] ~= owner) then return 'missing' end
if fields[1] ~= 'queued' and fields[1] ~= 'running' then return 'final' end
redis.call('HSET', k, 'cancel_requested', 1)
if fields[1] == 'queued' then
  finalize(P, id, 'cancelled', '', cjson.encode({stage='cancelled', iteration=0, total=0, fraction=0}),
           now, now_iso, ttl)
  return 'cancelled'
end
redis.call('HINCRBY', k, 'version', 1)
return 'flagged'
"""

# ARGV: prefix, now, now_iso, stale_after_s, max_attempts, ttl, limit, outbox_due_ms.
# Running jobs silent for stale_after_s: cancelled, failed or queued again (and put in the outbox).
# Returns a flat list {id, new status, ...}.
RECOVER = FINALIZE + """
local P, now, now_iso, stale_after = ARGV[1], tonumber(ARGV[2]), ARGV[3], tonumber(ARGV[4])
local max_attempts, ttl, limit, due = tonumber(ARGV[5]), tonumber(ARGV[6]), tonumber(ARGV[7]), ARGV[8]
local out = {}
local ids = redis.call('ZRANGEBYSCORE', P .. 'running', '-inf', now - stale_after, 'LIMIT', 0, limit)
for _, id in ipairs(ids) do
  local k = P .. 'job:' .. id
  local fields = redis.call('HMGET', k, 'status', 'worker', 'heartbeat')
  if fields[1] ~= 'running' then
    redis.call('ZREM', P .. 'running', id)
  else
    local reason = 'worker ' .. (fields[2] or '?') .. ' sent no heartbeat for ' ..
                   math.floor(now - tonumber(fields[3] or '0')) .. ' s'
    local settled = settle_dead(P, id, reason, max_attempts, now, now_iso, ttl)
    if not settled then
      redis.call('HSET', k, 'status', 'queued', 'progress',
                 cjson.encode({stage='requeued', iteration=0, total=0, fraction=0}))
      redis.call('HDEL', k, 'worker', 'worker_host', 'worker_pid', 'heartbeat')
      redis.call('HINCRBY', k, 'version', 1)
      redis.call('ZREM', P .. 'running', id)
      redis.call('SADD', P .. 'queued', id)
      redis.call('ZADD', P .. 'outbox', due, id)
      settled = 'queued'
    end
    table.insert(out, id)
    table.insert(out, settled)
  end
end
return out
"""

# ARGV: prefix, now_ms, lease_ms, limit. Jobs due in the outbox, each leased (moved lease_ms ahead) to the caller,
# who publishes their messages and then acknowledges. Returns a flat list {id, leased score, ...}.
TAKE_OUTBOX = """
local P, now, lease, limit = ARGV[1], tonumber(ARGV[2]), tonumber(ARGV[3]), tonumber(ARGV[4])
local out = {}
for _, id in ipairs(redis.call('ZRANGEBYSCORE', P .. 'outbox', '-inf', now, 'LIMIT', 0, limit)) do
  redis.call('ZADD', P .. 'outbox', now + lease, id)
  table.insert(out, id)
  table.insert(out, tostring(now + lease))
end
return out
"""

# ARGV: prefix, id, score. The job's message was published: out of the outbox, unless it was put back since.
ACK_OUTBOX = """
local P, id, score = ARGV[1], ARGV[2], ARGV[3]
local current = redis.call('ZSCORE', P .. 'outbox', id)
if current and tonumber(current) == tonumber(score) then redis.call('ZREM', P .. 'outbox', id) return 1 end
return 0
"""

# ARGV: prefix, cutoff, limit. Delete jobs finished before cutoff with their result, Idempotency-Key and index
# entries. Returns how many.
PRUNE = """
local P, cutoff, limit = ARGV[1], tonumber(ARGV[2]), tonumber(ARGV[3])
local n = 0
for _, status in ipairs({'succeeded', 'failed', 'cancelled'}) do
  local zf = P .. 'finished:' .. status
  for _, id in ipairs(redis.call('ZRANGEBYSCORE', zf, '-inf', cutoff, 'LIMIT', 0, limit)) do
    local k = P .. 'job:' .. id
    local fields = redis.call('HMGET', k, 'owner', 'idempotency_key')
    if fields[2] and fields[2] ~= '' then redis.call('DEL', P .. 'idem:' .. fields[1] .. ':' .. fields[2]) end
    redis.call('ZREM', P .. 'owner:' .. (fields[1] or ''), id)
    redis.call('SREM', P .. 'active:' .. (fields[1] or ''), id)
    redis.call('ZREM', P .. 'index', id)
    redis.call('DEL', k, P .. 'result:' .. id)
    redis.call('ZREM', zf, id)
    n = n + 1
  end
end
return n
"""
