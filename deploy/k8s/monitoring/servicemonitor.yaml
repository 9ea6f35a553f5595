# kube-prometheus-stack only picks up ServiceMonitors matching its serviceMonitorSelector
# (by default the label release: <helm release name>); add that label if yours needs it.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: evadrive
  labels:
    app.kubernetes.io/name: evadrive
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: evadrive
      app.kubernetes.io/component: server
  namespaceSelector:
    matchNames: ["evadrive"]
  endpoints:
    - port: metrics
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
      # The operator sets job="evadrive" (the Service name, which deploy/prometheus/alerts.yml
      # expects) and the namespace/pod labels that prometheus-adapter maps to the HPA's pods.
