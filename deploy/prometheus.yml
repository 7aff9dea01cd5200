# Prometheus for EARLY runs. Every embedded run writes <run dir>/prometheus_targets.json
# (one target per service, labelled with its role and name), so Prometheus finds the
# services of every run under runs/ without further configuration:
#   prometheus --config.file=deploy/prometheus.yml --storage.tsdb.path=/tmp/early-prom
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: early
    file_sd_configs:
      - files: ["../runs/*/prometheus_targets.json"]
        refresh_interval: 5s
