# Local stack: Redis, two pdcmatch replicas sharing it, nginx in front of them on :8080, and
# Prometheus scraping both replicas' /metrics. `docker compose -f deploy/compose.yaml up`.
#
# API keys: uncomment the `secrets` lines (here and at the bottom) and put the keys file
# (docs/internals.md, "API keys and tenants") at deploy/api-keys.
x-pdcmatch: &pdcmatch
  build:
    context: ..
    dockerfile: Dockerfile
  image: pdcmatch:latest
  environment: &pdcmatch-env
    PDCMATCH_BIND: "0.0.0.0:8080"
    PDCMATCH_WORKERS: "0"
    PDCMATCH_QUEUE_SIZE: "16"
    PDCMATCH_CACHE_DIR: "/var/lib/pdcmatch/cache"
    PDCMATCH_REDIS_URL: "redis://redis:6379/0"
    PDCMATCH_DRAIN_TIMEOUT_S: "30"
    # PDCMATCH_API_KEYS_FILE: "/run/secrets/api-keys"
  # secrets: [api-keys]
  depends_on:
    redis:
      condition: service_healthy
  # Longer than the drain timeout, so accepted work finishes before SIGKILL.
  stop_grace_period: 40s
  healthcheck:
    test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/health/ready"]
    interval: 10s
    timeout: 3s
    retries: 3
    start_period: 60s

services:
  redis:
    image: redis:7.2-alpine
    # Jobs and uploads survive a Redis restart (append-only file on the volume).
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 5
  pdcmatch-a:
    <<: *pdcmatch
    volumes:
      - pdcmatch-a-cache:/var/lib/pdcmatch/cache
  pdcmatch-b:
    <<: *pdcmatch
    volumes:
      - pdcmatch-b-cache:/var/lib/pdcmatch/cache
  proxy:
    image: nginx:1.27-alpine
    ports:
      - "8080:8080"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      pdcmatch-a:
        condition: service_healthy
      pdcmatch-b:
        condition: service_healthy
  prometheus:
    image: prom/prometheus:v2.53.0
    ports:
      - "9090:9090"
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    depends_on:
      - pdcmatch-a
      - pdcmatch-b

volumes:
  redis-data: {}
  pdcmatch-a-cache: {}
  pdcmatch-b-cache: {}
# secrets:
#   api-keys:
#     file: ./api-keys
