# Local stack: the service plus Prometheus scraping its /metrics.
services:
  pdcmatch:
    build:
      context: ..
      dockerfile: Dockerfile
    image: pdcmatch:latest
    ports:
      - "8080:8080"
    environment:
      PDCMATCH_BIND: "0.0.0.0:8080"
      PDCMATCH_WORKERS: "0"
      PDCMATCH_QUEUE_SIZE: "16"
      PDCMATCH_CACHE_DIR: "/var/lib/pdcmatch/cache"
    volumes:
      - pdcmatch-cache:/var/lib/pdcmatch/cache
    stop_grace_period: 40s
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/health/live"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
  prometheus:
    image: prom/prometheus:v2.53.0
    ports:
      - "9090:9090"
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    depends_on:
      - pdcmatch
volumes:
  pdcmatch-cache: {}
