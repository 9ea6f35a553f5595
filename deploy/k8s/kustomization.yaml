# The whole stack: kubectl apply -k deploy/k8s
# Needs the Prometheus Operator CRDs (ServiceMonitor, PrometheusRule), e.g. kube-prometheus-stack.
# Without them: kubectl apply -k deploy/k8s/base. Models: deploy/k8s/overlays/*.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base
  - monitoring
