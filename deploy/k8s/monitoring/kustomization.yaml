# Prometheus Operator objects (CRDs monitoring.coreos.com/v1).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: evadrive
labels:
  - pairs:
      app.kubernetes.io/part-of: evadrive
    includeSelectors: false
resources:
  - servicemonitor.yaml
  - prometheusrule.yaml
