# The service on Docker, distributed queue: Redis (append-only file on), two API replicas and two workers.
#
#   docker compose -f docker/compose.yaml up -d --build          # API replicas on :8000 and :8001
#   docker compose -f docker/compose.yaml up -d --scale worker=4  # more workers on this Docker host
#
# Workers on other machines run the same image with `worker` and GRASP_REDIS_URL pointing at this Redis
# (README: "Many machines"). A load balancer in front of the replicas is yours to choose; any replica answers
# for any job. Settings are the GRASP_* variables (docs/operations.md). On a Docker without bridge networks (the
# project's CI, .ci/docker.sh), the same services run on the host's network: GRASP_REDIS_PORT, GRASP_API1_PORT,
# GRASP_API2_PORT and GRASP_REDIS_URL=redis://127.0.0.1:PORT/0 keep them apart there.
x-grasp: &grasp
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      BASE_IMAGE: ${GRASP_BASE_IMAGE:-python:3.11-slim-bookworm}
  image: ${GRASP_IMAGE:-grasp-service}
  init: true
  restart: unless-stopped
  depends_on:
    - redis
  environment: &environment
    GRASP_QUEUE: celery
    GRASP_REDIS_URL: ${GRASP_REDIS_URL:-redis://redis:6379/0}
    GRASP_LOG_LEVEL: ${GRASP_LOG_LEVEL:-info}
    GRASP_QUEUE_LIMIT: ${GRASP_QUEUE_LIMIT:-64}
    GRASP_JOB_MAX_ATTEMPTS: ${GRASP_JOB_MAX_ATTEMPTS:-3}

services:
  redis:
    image: ${GRASP_REDIS_IMAGE:-redis:7.0-bookworm}
    command: ["redis-server", "--port", "${GRASP_REDIS_PORT:-6379}", "--appendonly", "yes",
              "--appendfsync", "everysec", "--save", "", "--protected-mode", "no", "--dir", "/data"]
    restart: unless-stopped
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "-p", "${GRASP_REDIS_PORT:-6379}", "ping"]
      interval: 5s

  api1:
    <<: *grasp
    environment:
      <<: *environment
      GRASP_PORT: ${GRASP_API1_PORT:-8000}
    ports:
      - "8000:${GRASP_API1_PORT:-8000}"

  api2:
    <<: *grasp
    environment:
      <<: *environment
      GRASP_PORT: ${GRASP_API2_PORT:-8000}
    ports:
      - "8001:${GRASP_API2_PORT:-8000}"

  worker:
    <<: *grasp
    command: ["worker"]
    scale: 2
    healthcheck:  # its pool processes beat in Redis
      test: ["CMD", "grasp-service", "worker", "--alive"]
      interval: 10s
      start_period: 120s

volumes:
  redis-data:
