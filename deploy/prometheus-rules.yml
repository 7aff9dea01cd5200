# Alert rules for EARLY runs; deploy/prometheus.yml loads them. Each alert is unit-tested
# in deploy/prometheus-rules.test.yml (`promtool test rules deploy/prometheus-rules.test.yml`).
groups:
  - name: early
    rules:
      - alert: EarlyServiceDown
        expr: up{job="early"} == 0
        for: 30s
        labels: {severity: page}
        annotations:
          summary: "{{ $labels.role }} {{ $labels.service }} of run {{ $labels.run }} does not answer scrapes"

      # The broker sees who can demonstrate; with budget left and nobody alive, queries wait forever.
      - alert: EarlyNoDemonstratorAlive
        expr: early_demo_budget_remaining{job="early"} > 0 and early_demonstrators_alive{job="early"} == 0
        for: 1m
        labels: {severity: page}
        annotations:
          summary: "run {{ $labels.run }}: no demonstrator alive while {{ $value }} demos of budget remain"

      - alert: EarlyRejectedMessagesRising
        expr: sum by (run, role) (rate(early_rejected_messages_total{job="early"}[5m])) > 0.1
        for: 2m
        labels: {severity: warn}
        annotations:
          summary: "run {{ $labels.run }}: the {{ $labels.role }} drops {{ $value }} bad messages/s"

      - alert: EarlyDemoLatencyHigh
        expr: histogram_quantile(0.9, sum by (run, le) (rate(early_demo_latency_seconds_bucket{job="early"}[10m]))) > 120
        for: 5m
        labels: {severity: warn}
        annotations:
          summary: "run {{ $labels.run }}: 9 in 10 demos take more than {{ $value }} s to arrive"

      # Env steps keep arriving (actors live) but no update is made: the learner's loop is stuck.
      - alert: EarlyLearnerStalled
        expr: rate(early_learner_updates_total{job="early"}[2m]) == 0 and rate(early_learner_env_steps_total{job="early"}[2m]) > 0
        for: 2m
        labels: {severity: page}
        annotations:
          summary: "run {{ $labels.run }}: the learner receives steps but makes no updates"
