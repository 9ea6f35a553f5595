# Ingress to the evadrive pods: gRPC (50051) only from this namespace and from namespaces
# labelled evadrive.io/clients=true; /metrics (9090) only from the monitoring namespace (where
# kube-prometheus-stack's Prometheus runs, see k8s/prometheus-adapter/values.yaml). Every other
# ingress and all egress (the server opens no connections) is denied.
#   kubectl label namespace my-app evadrive.io/clients=true     # let my-app's pods call gRPC
# Needs a CNI that enforces NetworkPolicy (Calico, Cilium, ...); others ignore it silently.
# The kubelet's gRPC probes come from the node and are not blocked by these CNIs.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: evadrive
  labels:
    app.kubernetes.io/name: evadrive
    app.kubernetes.io/component: server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: evadrive
      app.kubernetes.io/component: server
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - from:
        # Any pod in the namespace of this policy (evadrive).
        - podSelector: {}
        # Any pod in a namespace that opted in.
        - namespaceSelector:
            matchLabels:
              evadrive.io/clients: "true"
      ports:
        - port: 50051
          protocol: TCP
    - from:
        # kubernetes.io/metadata.name is set on every namespace by the API server (>= 1.21).
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: 9090
          protocol: TCP
  # No egress rules: nothing leaves the pods (replies to allowed ingress still flow).
  egress: []
