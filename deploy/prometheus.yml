global:
  scrape_interval: 15s
scrape_configs:
  - job_name: pdcmatch
    metrics_path: /metrics
    static_configs:
      - targets: ["pdcmatch-a:8080", "pdcmatch-b:8080"]
