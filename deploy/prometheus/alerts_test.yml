# promtool test rules deploy/prometheus/alerts_test.yml
rule_files:
  - alerts.yml
evaluation_interval: 1m
tests:
  - name: errors and a full queue fire; healthy traffic does not
    interval: 1m
    input_series:
      # 100 OK/min and 10 UNAVAILABLE/min: 9% errors.
      - series: 'evadrive_requests_total{job="evadrive",instance="a:9090",api="native",code="OK"}'
        values: '0+100x20'
      - series: 'evadrive_requests_total{job="evadrive",instance="a:9090",api="native",code="UNAVAILABLE"}'
        values: '0+10x20'
      - series: 'evadrive_queue_depth{job="evadrive",instance="a:9090"}'
        values: '250x20'
      - series: 'up{job="evadrive",instance="a:9090"}'
        values: '1x20'
      # A second job that is healthy: 1 INVALID_ARGUMENT per 100 OK is a client error.
      - series: 'evadrive_requests_total{job="other",instance="b:9090",api="kserve",code="OK"}'
        values: '0+100x20'
      - series: 'evadrive_requests_total{job="other",instance="b:9090",api="kserve",code="INVALID_ARGUMENT"}'
        values: '0+1x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: EvadriveHighErrorRate
        exp_alerts:
          - exp_labels: {severity: critical, job: evadrive}
            exp_annotations:
              summary: "evadrive: 9.091% of requests fail"
              description: >-
                More than 5% of Plan/ModelInfer requests of evadrive ended with a server-side
                gRPC error over the last 5 minutes. Check evadrive_requests_total by code: RESOURCE_EXHAUSTED
                means the queue is full (scale out), DEADLINE_EXCEEDED that requests wait too long.
      - eval_time: 15m
        alertname: EvadriveQueueSaturated
        exp_alerts:
          - exp_labels: {severity: warning, job: evadrive, instance: "a:9090"}
            exp_annotations:
              summary: "evadrive: queue at 250 on a:9090"
              description: >-
                The batching queue of a:9090 holds more than 80% of --max-queue for
                2 minutes. The replica is CPU-bound: add replicas (the HPA's queue-depth metric should
                already be doing so) or lower the iteration count clients ask for.
      - eval_time: 15m
        alertname: EvadriveTargetDown
        exp_alerts: []
      - eval_time: 15m
        alertname: EvadriveLoadShedding
        exp_alerts: []

  - name: p99 latency per iteration count
    interval: 1m
    input_series:
      # 60 requests/min at iterations=4, all slower than 1 s; iterations=1 all under 10 ms.
      - series: 'evadrive_request_duration_seconds_bucket{job="evadrive",api="native",iterations="4",le="0.01"}'
        values: '0+0x20'
      - series: 'evadrive_request_duration_seconds_bucket{job="evadrive",api="native",iterations="4",le="1"}'
        values: '0+0x20'
      - series: 'evadrive_request_duration_seconds_bucket{job="evadrive",api="native",iterations="4",le="+Inf"}'
        values: '0+60x20'
      - series: 'evadrive_request_duration_seconds_count{job="evadrive",api="native",iterations="4"}'
        values: '0+60x20'
      - series: 'evadrive_request_duration_seconds_bucket{job="evadrive",api="native",iterations="1",le="0.01"}'
        values: '0+60x20'
      - series: 'evadrive_request_duration_seconds_bucket{job="evadrive",api="native",iterations="1",le="1"}'
        values: '0+60x20'
      - series: 'evadrive_request_duration_seconds_bucket{job="evadrive",api="native",iterations="1",le="+Inf"}'
        values: '0+60x20'
      - series: 'evadrive_request_duration_seconds_count{job="evadrive",api="native",iterations="1"}'
        values: '0+60x20'
    alert_rule_test:
      - eval_time: 18m
        alertname: EvadriveHighLatencyP99
        exp_alerts:
          - exp_labels: {severity: warning, job: evadrive, iterations: "4"}
            exp_annotations:
              summary: "evadrive: p99 latency 1s at 4 iterations"
              description: >-
                The 99th percentile of request latency of evadrive (iterations=4)
                is above 500 ms for 10 minutes. Compare evadrive_queue_duration_seconds (waiting: scale out)
                with evadrive_compute_duration_seconds (computing: a bigger node or fewer iterations).
