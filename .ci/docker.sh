#!/usr/bin/env bash
# docker/ built and run as DESIGN §9 says it works on the project's machines (no image registry): a Debian bookworm
# base made by debootstrap and imported, a daemon of its own with no bridge network, builds and containers on the
# host's network. Then: the service image answers /readyz and the README's curl as its non-root user, and the
# compose stack (Redis with AOF, 2 API replicas, 2 workers) runs one whole-body job submitted to one replica and
# followed through the other.
#
#   .ci/docker.sh                           # what .ci/run does (needs root; installs Debian's docker.io,
#                                           # docker-compose, debootstrap when missing)
#   GRASP_DOCKER_WORK=/tmp/d .ci/docker.sh  # keep the daemon's data (and the base image) between runs
set -euo pipefail
cd "$(dirname "$0")/.."
t0=$(date +%s)
step() { echo "== docker: $* ($(($(date +%s) - t0)) s)"; }

need=()
command -v debootstrap > /dev/null || need+=(debootstrap)
[ -x /usr/bin/docker ] && [ -x /usr/sbin/dockerd ] || need+=(docker.io)
command -v docker-compose > /dev/null || need+=(docker-compose)
if [ ${#need[@]} -gt 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" > /dev/null
fi
docker() { /usr/bin/docker "$@"; }  # Debian's client, the daemon's own version

work=${GRASP_DOCKER_WORK:-$(mktemp -d /tmp/grasp-docker.XXXXXX)}
mkdir -p "$work"
export DOCKER_HOST="unix://$work/docker.sock"
project=graspci
dockerd --bridge=none --iptables=false --ip-masq=false --data-root "$work/data" --exec-root "$work/exec" \
    --pidfile "$work/docker.pid" -H "$DOCKER_HOST" > "$work/dockerd.log" 2>&1 &
dockerd_pid=$!
cleanup() {
    [ -f "$work/compose.host.yaml" ] && docker-compose -p "$project" -f "$work/compose.host.yaml" down -v \
        > /dev/null 2>&1 || true
    docker rm -f grasp-ci-api > /dev/null 2>&1 || true
    kill "$dockerd_pid" 2> /dev/null || true
    wait "$dockerd_pid" 2> /dev/null || true
    rm -f docker/build-extra/ca.crt docker/build-extra/*.whl
    # what the daemon leaves mounted under its folders (its network namespace handle), innermost first
    awk -v w="$work/" 'index($2, w) == 1 {print $2}' /proc/mounts | sort -r | xargs -r umount 2> /dev/null || true
    [ -n "${GRASP_DOCKER_WORK:-}" ] || rm -rf "$work" || true
}
trap 'rc=$?; cleanup; exit $rc' EXIT
for _ in $(seq 1 60); do docker info > /dev/null 2>&1 && break; sleep 0.5; done
docker info --format 'dockerd {{.ServerVersion}}, storage {{.Driver}}'

# --- the base image: Debian bookworm from the machine's configured mirror (read here, never written to the repo) ---
if ! docker image inspect local/bookworm > /dev/null 2>&1; then
    mirror=$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/*.sources 2> /dev/null || true)
    [ -n "$mirror" ] || mirror=$(awk '$1 == "deb" {print $2; exit}' /etc/apt/sources.list)
    debootstrap --variant=minbase bookworm "$work/rootfs" "$mirror" > "$work/debootstrap.log" 2>&1 \
        || { tail -20 "$work/debootstrap.log"; exit 1; }
    tar -C "$work/rootfs" -c . | docker import - local/bookworm > /dev/null
    rm -rf "$work/rootfs"
fi
step "base image local/bookworm"

# --- the service image: the machine's CA bundle (its TLS proxy) and CPU torch wheel, in CI only ---
cert=$(python3 -m pip config get global.cert 2> /dev/null || true)
cp "${cert:-/etc/ssl/certs/ca-certificates.crt}" docker/build-extra/ca.crt
links=$(python3 -m pip config get global.find-links 2> /dev/null || true)
build_args=(--build-arg BASE_IMAGE=local/bookworm --build-arg PIP_CERT=/build-extra/ca.crt)
torch_pin=$(sed -n 's/^torch==//p' constraints.txt)
wheel=$(ls "${links:-/nonexistent}"/torch-"$torch_pin"+cpu-*.whl 2> /dev/null | head -1 || true)
if [ -n "$wheel" ]; then
    cp "$wheel" docker/build-extra/
    build_args+=(--build-arg PIP_FIND_LINKS=/build-extra --build-arg PIP_EXTRA_INDEX_URL=)
fi
docker build -q --network host -f docker/Dockerfile "${build_args[@]}" -t local/grasp-service . > "$work/build.log" 2>&1 \
    || { tail -40 "$work/build.log"; exit 1; }
docker build -q --network host --build-arg BASE_IMAGE=local/bookworm -t local/redis - < docker/redis.Dockerfile \
    > "$work/build-redis.log" 2>&1 || { tail -40 "$work/build-redis.log"; exit 1; }
step "images built"

free_port() { python3 -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])"; }
wait_ready() {  # URL, seconds
    for _ in $(seq 1 $(($2 * 2))); do
        curl -sf "$1/readyz" > /dev/null && return 0
        sleep 0.5
    done
    return 1
}

# --- the image alone: /readyz, its health check, the README's curl, its user ---
port=$(free_port)
docker run -d --name grasp-ci-api --network host -e GRASP_PORT="$port" local/grasp-service > /dev/null
if ! wait_ready "http://127.0.0.1:$port" 120; then docker logs grasp-ci-api 2>&1 | tail -40; exit 1; fi
step "the image answers /readyz"
uid=$(docker exec grasp-ci-api id -u)
[ "$uid" = 10001 ] || { echo "the service runs as uid $uid, not 10001"; exit 1; }
curl -sf -X POST "http://127.0.0.1:$port/v1/reaching-field" -H 'content-type: application/json' \
    -d @openapi/examples/reaching_field_shelf.json | python3 -c "
import json, sys
r = json.load(sys.stdin)
assert r['samples'] and len(r['samples'][0]['direction']) == 3, r
print('README curl: reaching field,', len(r['samples']), 'direction(s) in', r['timing_ms']['total'], 'ms')"
for _ in $(seq 1 60); do
    health=$(docker inspect --format '{{.State.Health.Status}}' grasp-ci-api)
    [ "$health" = healthy ] && break
    sleep 1
done
[ "$health" = healthy ] || { echo "the container's HEALTHCHECK says $health"; exit 1; }
docker rm -f grasp-ci-api > /dev/null
step "the image: healthy, uid 10001, README curl"

# --- the compose stack: docker/compose.yaml as resolved by docker-compose, with one change, since this daemon has no
# bridge network: every service on the host's network (its own ports over 127.0.0.1) instead of published ports ---
export GRASP_IMAGE=local/grasp-service GRASP_REDIS_IMAGE=local/redis GRASP_REDIS_PORT=$(free_port)
export GRASP_API1_PORT=$(free_port) GRASP_API2_PORT=$(free_port)
export GRASP_REDIS_URL="redis://127.0.0.1:$GRASP_REDIS_PORT/0"
docker-compose -f docker/compose.yaml config | /usr/bin/python3 -c "
import sys, yaml
stack, written = yaml.safe_load(sys.stdin), yaml.safe_load(open('docker/compose.yaml'))
for name, service in stack['services'].items():
    service.pop('ports', None)
    service['network_mode'] = 'host'
    if 'scale' in written['services'][name]:  # kept by 'up', dropped by 'config'
        service['scale'] = written['services'][name]['scale']
stack.pop('networks', None)
yaml.safe_dump(stack, sys.stdout)" > "$work/compose.host.yaml"
compose() { docker-compose -p "$project" -f "$work/compose.host.yaml" "$@"; }
compose up -d --no-build
for p in "$GRASP_API1_PORT" "$GRASP_API2_PORT"; do
    wait_ready "http://127.0.0.1:$p" 180 || { compose logs --tail 40; exit 1; }
done
workers=$(compose ps -q worker | wc -l)
[ "$workers" = 2 ] || { echo "the stack runs $workers workers, not 2"; compose ps; exit 1; }
step "the compose stack is up (2 replicas ready, $workers workers)"
python3 - "http://127.0.0.1:$GRASP_API1_PORT" "http://127.0.0.1:$GRASP_API2_PORT" <<'EOF' || { compose logs --tail 60; exit 1; }
import json, sys, time, urllib.request

first, second = sys.argv[1], sys.argv[2]
body = json.load(open("openapi/examples/wholebody_shelf.json"))
req = urllib.request.Request(f"{first}/v1/wholebody", data=json.dumps(body).encode(), method="POST",
                             headers={"content-type": "application/json"})
with urllib.request.urlopen(req, timeout=60) as r:
    assert r.status in (200, 202), r.status
    job = json.load(r)
deadline = time.monotonic() + 600
while True:  # followed through the other replica
    with urllib.request.urlopen(f"{second}/v1/jobs/{job['job_id']}", timeout=60) as r:
        job = json.load(r)
    if job["status"] in ("succeeded", "failed", "cancelled") or time.monotonic() > deadline:
        break
    time.sleep(1)
assert job["status"] == "succeeded", job
result = job["result"]
print(f"whole-body job {job['job_id']} through the stack: {job['status']}, {len(result['samples'])} sample(s), "
      f"{result['timing_ms']['total'] / 1000:.1f} s")
EOF
step "a whole-body job through the compose stack"
