apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: evadrive
  labels:
    app.kubernetes.io/name: evadrive
    app.kubernetes.io/component: server
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: evadrive
      app.kubernetes.io/component: server
