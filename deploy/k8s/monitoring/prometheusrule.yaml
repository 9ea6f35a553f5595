# GENERATED from deploy/prometheus/alerts.yml, the one source of the rules (tests/deploy checks
# that spec.groups equals it). Regenerate: python3 deploy/k8s/monitoring/sync_rules.py
# kube-prometheus-stack only loads PrometheusRules matching its ruleSelector (by default the
# label release: <helm release name>); add that label if yours needs it.
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: evadrive
  labels:
    app.kubernetes.io/name: evadrive
spec:
  groups:
  - name: evadrive.alerts
    rules:
    - alert: EvadriveHighErrorRate
      expr: |
        sum by (namespace, job) (rate(evadrive_requests_total{code=~"UNKNOWN|INTERNAL|UNAVAILABLE|DEADLINE_EXCEEDED|RESOURCE_EXHAUSTED|DATA_LOSS|UNIMPLEMENTED"}[5m]))
          /
        sum by (namespace, job) (rate(evadrive_requests_total[5m]))
          > 0.05
      for: 5m
      labels:
        severity: critical
      annotations:
        summary: 'evadrive: {{ $value | humanizePercentage }} of requests fail'
        description: 'More than 5% of Plan/ModelInfer requests of {{ $labels.job }} ended with a server-side
          gRPC error over the last 5 minutes. Check evadrive_requests_total by code: RESOURCE_EXHAUSTED
          means the queue is full (scale out), DEADLINE_EXCEEDED that requests wait too long.'
    - alert: EvadriveHighLatencyP99
      expr: |
        histogram_quantile(0.99, sum by (namespace, job, iterations, le) (rate(evadrive_request_duration_seconds_bucket[5m])))
          > 0.5
        and on (namespace, job, iterations)
        sum by (namespace, job, iterations) (rate(evadrive_request_duration_seconds_count[5m])) > 0.5
      for: 10m
      labels:
        severity: warning
      annotations:
        summary: 'evadrive: p99 latency {{ $value | humanizeDuration }} at {{ $labels.iterations }} iterations'
        description: 'The 99th percentile of request latency of {{ $labels.job }} (iterations={{ $labels.iterations
          }}) is above 500 ms for 10 minutes. Compare evadrive_queue_duration_seconds (waiting: scale
          out) with evadrive_compute_duration_seconds (computing: a bigger node or fewer iterations).'
    - alert: EvadriveQueueSaturated
      expr: |
        max by (namespace, job, instance) (evadrive_queue_depth) > 204
      for: 2m
      labels:
        severity: warning
      annotations:
        summary: 'evadrive: queue at {{ $value }} on {{ $labels.instance }}'
        description: 'The batching queue of {{ $labels.instance }} holds more than 80% of --max-queue
          for 2 minutes. The replica is CPU-bound: add replicas (the HPA''s queue-depth metric should
          already be doing so) or lower the iteration count clients ask for.'
    - alert: EvadriveLoadShedding
      expr: |
        sum by (namespace, job) (rate(evadrive_requests_total{code="RESOURCE_EXHAUSTED"}[5m])) > 0
      for: 5m
      labels:
        severity: warning
      annotations:
        summary: 'evadrive: requests refused with RESOURCE_EXHAUSTED'
        description: '{{ $labels.job }} refuses {{ $value | humanize }} requests/s because the queue is
          full.'
    - alert: EvadriveRequestsExpireInQueue
      expr: |
        sum by (namespace, job) (rate(evadrive_dropped_requests_total{reason="deadline"}[5m])) > 0.1
      for: 10m
      labels:
        severity: warning
      annotations:
        summary: 'evadrive: requests expire before they are computed'
        description: '{{ $value | humanize }} requests/s of {{ $labels.job }} reach their deadline while
          queued.'
    - alert: EvadriveTargetDown
      expr: |
        up{job="evadrive"} == 0
      for: 2m
      labels:
        severity: critical
      annotations:
        summary: 'evadrive: metrics endpoint {{ $labels.instance }} is down'
        description: Prometheus cannot scrape {{ $labels.instance }} for 2 minutes.
