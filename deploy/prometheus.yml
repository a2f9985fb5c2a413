global:
  scrape_interval: 15s
scrape_configs:
  - job_name: pdcmatch
    metrics_path: /metrics
    static_configs:
      - targets: ["pdcmatch:8080"]
