# promtool test rules deploy/prometheus-rules.test.yml
rule_files: [prometheus-rules.yml]
evaluation_interval: 15s
tests:
  - interval: 15s
    input_series:
      - series: 'up{job="early", run="r", role="actor", service="a0"}'
        values: '1 1 0 0 0 0 0'
      - series: 'up{job="early", run="r", role="learner", service="learner"}'
        values: '1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 15s
        alertname: EarlyServiceDown
        exp_alerts: []
      - eval_time: 90s
        alertname: EarlyServiceDown
        exp_alerts:
          - exp_labels: {severity: page, job: early, run: r, role: actor, service: a0}
            exp_annotations:
              summary: "actor a0 of run r does not answer scrapes"

  - interval: 15s
    input_series:
      - series: 'early_demonstrators_alive{job="early", run="r", role="broker", service="broker"}'
        values: '1 1 0x10'
      - series: 'early_demo_budget_remaining{job="early", run="r", role="broker", service="broker"}'
        values: '40x12'
      - series: 'early_demonstrators_alive{job="early", run="done", role="broker", service="broker"}'
        values: '0x12'
      - series: 'early_demo_budget_remaining{job="early", run="done", role="broker", service="broker"}'
        values: '0x12'
    alert_rule_test:
      - eval_time: 60s
        alertname: EarlyNoDemonstratorAlive
        exp_alerts: []
      - eval_time: 150s
        alertname: EarlyNoDemonstratorAlive
        exp_alerts:
          - exp_labels: {severity: page, job: early, run: r, role: broker, service: broker}
            exp_annotations:
              summary: "run r: no demonstrator alive while 40 demos of budget remain"

  - interval: 15s
    input_series:
      # 30 rejections per 15 s: 2 per second.
      - series: 'early_rejected_messages_total{job="early", run="r", role="learner", service="learner", kind="demo", reason="bad_shape"}'
        values: '0+30x40'
      - series: 'early_rejected_messages_total{job="early", run="r", role="actor", service="a0", kind="weights", reason="bad_shape"}'
        values: '0x40'
    alert_rule_test:
      - eval_time: 1m
        alertname: EarlyRejectedMessagesRising
        exp_alerts: []
      - eval_time: 8m
        alertname: EarlyRejectedMessagesRising
        exp_alerts:
          - exp_labels: {severity: warn, run: r, role: learner}
            exp_annotations:
              summary: "run r: the learner drops 2 bad messages/s"

  - interval: 1m
    input_series:
      # Every demo takes between 120 and 300 s.
      - series: 'early_demo_latency_seconds_bucket{job="early", run="r", le="60"}'
        values: '0x20'
      - series: 'early_demo_latency_seconds_bucket{job="early", run="r", le="120"}'
        values: '0x20'
      - series: 'early_demo_latency_seconds_bucket{job="early", run="r", le="300"}'
        values: '0+1x20'
      - series: 'early_demo_latency_seconds_bucket{job="early", run="r", le="+Inf"}'
        values: '0+1x20'
    alert_rule_test:
      - eval_time: 3m
        alertname: EarlyDemoLatencyHigh
        exp_alerts: []
      - eval_time: 16m
        alertname: EarlyDemoLatencyHigh
        exp_alerts:
          - exp_labels: {severity: warn, run: r}
            exp_annotations:
              summary: "run r: 9 in 10 demos take more than 282 s to arrive"

  - interval: 15s
    input_series:
      - series: 'early_learner_env_steps_total{job="early", run="r", role="learner", service="learner"}'
        values: '0+100x30'
      - series: 'early_learner_updates_total{job="early", run="r", role="learner", service="learner"}'
        values: '0+100x10 1000x20'
    alert_rule_test:
      - eval_time: 2m
        alertname: EarlyLearnerStalled
        exp_alerts: []
      - eval_time: 7m
        alertname: EarlyLearnerStalled
        exp_alerts:
          - exp_labels: {severity: page, job: early, run: r, role: learner, service: learner}
            exp_annotations:
              summary: "run r: the learner receives steps but makes no updates"
