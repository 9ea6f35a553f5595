# Helm values for prometheus-adapter (prometheus-community/prometheus-adapter), exposing the
# server's queue depth to the HPA as the Pods metric "evadrive_queue_depth":
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/k8s/prometheus-adapter/values.yaml
# Check:  kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/evadrive/pods/*/evadrive_queue_depth"
prometheus:
  # The Prometheus that scrapes the ServiceMonitor (kube-prometheus-stack's service here).
  url: http://prometheus-operated.monitoring.svc
  port: 9090
rules:
  default: false
  custom:
    # A gauge: the value per pod as it is, no rate(). namespace/pod labels are set by the
    # Prometheus Operator's scrape config and map the series onto the HPA's pods.
    - seriesQuery: 'evadrive_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: "^evadrive_queue_depth$"
        as: "evadrive_queue_depth"
      metricsQuery: 'max by (<<.GroupBy>>) (<<.Series>>{<<.LabelMatchers>>})'
