# evadrive alert rules: one source for Compose (mounted into Prometheus), for plain Prometheus
# (rule_files) and for Kubernetes (deploy/k8s/monitoring/prometheusrule.yaml carries the same
# groups; tests/deploy checks they are equal). Check with:
#   promtool check rules deploy/prometheus/alerts.yml
#   promtool test rules deploy/prometheus/alerts_test.yml
#
# Thresholds are starting points: the p99 threshold depends on the model and the hardware (the
# tiny model answers in milliseconds, the paper model on 2 CPU cores in tens to hundreds), and
# the queue threshold assumes the default --max-queue 256 (80% of it). Adjust both with your
# flags. Aggregation is by (namespace, job): in Compose there is no namespace label, in Kubernetes
# the ServiceMonitor's job is the Service name, "evadrive".
groups:
  - name: evadrive.alerts
    rules:
      - alert: EvadriveHighErrorRate
        # Server-side failures only: client mistakes (INVALID_ARGUMENT, UNAUTHENTICATED,
        # CANCELLED by the client, ...) do not page anyone.
        expr: |
          sum by (namespace, job) (rate(evadrive_requests_total{code=~"UNKNOWN|INTERNAL|UNAVAILABLE|DEADLINE_EXCEEDED|RESOURCE_EXHAUSTED|DATA_LOSS|UNIMPLEMENTED"}[5m]))
            /
          sum by (namespace, job) (rate(evadrive_requests_total[5m]))
            > 0.05
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "evadrive: {{ $value | humanizePercentage }} of requests fail"
          description: >-
            More than 5% of Plan/ModelInfer requests of {{ $labels.job }} ended with a server-side
            gRPC error over the last 5 minutes. Check evadrive_requests_total by code: RESOURCE_EXHAUSTED
            means the queue is full (scale out), DEADLINE_EXCEEDED that requests wait too long.

      - alert: EvadriveHighLatencyP99
        # Per iteration count, since 4 rounds cost about 4x one round. Only with enough traffic
        # (0.5 req/s) for the quantile to mean something.
        expr: |
          histogram_quantile(0.99, sum by (namespace, job, iterations, le) (rate(evadrive_request_duration_seconds_bucket[5m])))
            > 0.5
          and on (namespace, job, iterations)
          sum by (namespace, job, iterations) (rate(evadrive_request_duration_seconds_count[5m])) > 0.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "evadrive: p99 latency {{ $value | humanizeDuration }} at {{ $labels.iterations }} iterations"
          description: >-
            The 99th percentile of request latency of {{ $labels.job }} (iterations={{ $labels.iterations }})
            is above 500 ms for 10 minutes. Compare evadrive_queue_duration_seconds (waiting: scale out)
            with evadrive_compute_duration_seconds (computing: a bigger node or fewer iterations).

      - alert: EvadriveQueueSaturated
        # 80% of the default --max-queue 256; beyond 256 requests are refused (RESOURCE_EXHAUSTED).
        expr: |
          max by (namespace, job, instance) (evadrive_queue_depth) > 204
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "evadrive: queue at {{ $value }} on {{ $labels.instance }}"
          description: >-
            The batching queue of {{ $labels.instance }} holds more than 80% of --max-queue for
            2 minutes. The replica is CPU-bound: add replicas (the HPA's queue-depth metric should
            already be doing so) or lower the iteration count clients ask for.

      - alert: EvadriveLoadShedding
        expr: |
          sum by (namespace, job) (rate(evadrive_requests_total{code="RESOURCE_EXHAUSTED"}[5m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "evadrive: requests refused with RESOURCE_EXHAUSTED"
          description: >-
            {{ $labels.job }} refuses {{ $value | humanize }} requests/s because the queue is full.

      - alert: EvadriveRequestsExpireInQueue
        expr: |
          sum by (namespace, job) (rate(evadrive_dropped_requests_total{reason="deadline"}[5m])) > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "evadrive: requests expire before they are computed"
          description: >-
            {{ $value | humanize }} requests/s of {{ $labels.job }} reach their deadline while queued.

      - alert: EvadriveTargetDown
        expr: |
          up{job="evadrive"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "evadrive: metrics endpoint {{ $labels.instance }} is down"
          description: "Prometheus cannot scrape {{ $labels.instance }} for 2 minutes."
