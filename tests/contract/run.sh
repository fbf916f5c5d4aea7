#!/usr/bin/env bash
# Contract fuzzing: schemathesis (every check, a fixed seed, all four phases) against a real `grasp-service serve`
# with API keys on — two keys, alice and bob, so that schemathesis also checks that neither reads the other's
# jobs. Bounded: MAX_EXAMPLES cases per operation and phase (default 50); killed (a failure) after MAX_TIME seconds
# (default 600).
# Exit 0 only with no failure; the report lands in $ST_REPORT_DIR (default: a temporary folder).
# Usage: tests/contract/run.sh   (from anywhere; the environment with schemathesis installed must be active)
set -euo pipefail
cd "$(dirname "$0")/../.."
examples=${MAX_EXAMPLES:-50}
max_time=${MAX_TIME:-600}
data=$(mktemp -d)
report=${ST_REPORT_DIR:-$data/report}
port=$(python -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
alice=$(python -c "from service.api.auth import new_key; print(new_key())")
bob=$(python -c "from service.api.auth import new_key; print(new_key())")
cat > "$data/auth.json" <<EOF
{"auth": [{"name": "alice", "fixedHeaders": [{"name": "Authorization", "value": "Bearer $alice"}]},
          {"name": "bob", "fixedHeaders": [{"name": "X-API-Key", "value": "$bob"}]}]}
EOF
# Every check but use_after_free: DELETE /v1/jobs/{job_id} cancels a job, and the cancelled job stays readable (status
# `cancelled`) until its retention ends (docs/api.md, Jobs), so a read after the DELETE is a 200 by design.
# The request rate is raised so that the fuzzer tests the contract rather than the quota (tests/e2e/test_keys_e2e.py
# tests the quotas); everything else is the default deployment.
GRASP_API_KEYS="alice:$alice,bob:$bob" GRASP_RATE_LIMIT_PER_MIN=1000000 GRASP_PORT=$port GRASP_DATA_DIR=$data \
    GRASP_LOG_LEVEL=warning GRASP_WORKERS=1 python -m service.cli serve > "$data/serve.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true; wait $server 2>/dev/null || true' EXIT
for _ in $(seq 1 240); do
    curl -sf "http://127.0.0.1:$port/readyz" > /dev/null && break
    sleep 0.5
done
start=$(date +%s)
status=0
PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} SCHEMATHESIS_HOOKS=tests.contract.schemathesis_hooks timeout "$max_time" \
    schemathesis --config-file tests/contract/schemathesis.toml --no-color run "http://127.0.0.1:$port/openapi.json" \
    --checks all --exclude-checks use_after_free --seed 20261224 --max-examples "$examples" --phases examples,coverage,fuzzing,stateful \
    --auth-wfc "$data/auth.json" --workers 2 --request-timeout 120 \
    --generation-database none --report junit,ndjson --report-dir "$report" || status=$?
echo "contract fuzzing took $(( $(date +%s) - start )) s; report in $report"
python -m tests.contract.summarize "$report"/ndjson-*.ndjson || status=1  # cases per phase, per check
if grep -q "Traceback\|internal_error" "$data/serve.log"; then
    echo "the server logged an internal error:"; cat "$data/serve.log"; status=1
fi
exit $status
