# Prometheus for EARLY runs. While an embedded run runs, its services are listed (one
# target per service, labelled with run, role and name) in runs/.prometheus/<run>.json,
# beside the run directories, so Prometheus finds every run without more configuration:
#   prometheus --config.file=deploy/prometheus.yml --storage.tsdb.path=/tmp/early-prom
global:
  scrape_interval: 5s
  evaluation_interval: 15s
rule_files: [prometheus-rules.yml]
scrape_configs:
  - job_name: early
    file_sd_configs:
      - files: ["../runs/.prometheus/*.json"]
        refresh_interval: 5s
