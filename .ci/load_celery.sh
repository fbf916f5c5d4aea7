#!/usr/bin/env bash
# The bounded load test against the distributed backend: a real redis-server (AOF on), one API replica with
# GRASP_QUEUE=celery and two `grasp-service worker` processes, then 8 clients for 60 s (with 8 small whole-body
# jobs, each followed to its end); any 5xx, unexpected status or job that does not succeed fails.
# Usage: .ci/load_celery.sh   (the environment with the service installed must be active)
set -euo pipefail
cd "$(dirname "$0")/.."
free_port() { python -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])"; }
data=$(mktemp -d)
rport=$(free_port)
port=$(free_port)
pids=()
cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2> /dev/null || true; done
    for p in "${pids[@]}"; do wait "$p" 2> /dev/null || true; done
}
trap cleanup EXIT
redis-server --port "$rport" --bind 127.0.0.1 --dir "$data" --appendonly yes --save '' > "$data/redis.log" 2>&1 &
pids+=($!)
export GRASP_QUEUE=celery GRASP_REDIS_URL="redis://127.0.0.1:$rport/0" GRASP_LOG_LEVEL=warning
for i in 1 2; do
    grasp-service worker --concurrency 1 > "$data/worker$i.log" 2>&1 &
    pids+=($!)
done
GRASP_PORT=$port grasp-service serve > "$data/serve.log" 2>&1 &
pids+=($!)
python - <<'PY'
import time

from service.jobs.backend import QueueUnavailable
from service.jobs.redis_store import RedisJobStore
from service.settings import Settings

store, deadline = RedisJobStore(Settings().redis_url), time.monotonic() + 300
while True:  # both workers' pool processes beat: their models are loaded
    try:
        if len(store.worker_names(within_s=5)) >= 2:
            break
    except QueueUnavailable:  # redis-server still starting
        pass
    assert time.monotonic() < deadline, "the two workers did not come up"
    time.sleep(0.5)
print("2 workers up:", ", ".join(sorted(store.worker_names(within_s=5))))
PY
for _ in $(seq 1 240); do
    curl -sf "http://127.0.0.1:$port/readyz" > /dev/null && break
    sleep 0.5
done
if ! grasp-service bench load --url "http://127.0.0.1:$port" --clients 8 --duration 60; then
    echo "load test (celery) failed; logs:"; tail -n 40 "$data"/serve.log "$data"/worker*.log; exit 1
fi
