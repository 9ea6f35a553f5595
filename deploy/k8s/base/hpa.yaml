# Scales on CPU and on the per-pod queue depth. The Pods metric evadrive_queue_depth comes from
# the custom metrics API (custom.metrics.k8s.io), served by prometheus-adapter with the rule in
# deploy/k8s/prometheus-adapter/values.yaml. Without an adapter the HPA still scales on CPU
# (and reports the missing metric in its conditions).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: evadrive
  labels:
    app.kubernetes.io/name: evadrive
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: evadrive
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
    # Half a batch (--max-batch 32) waiting per pod on average: requests start to wait for a
    # batch slot instead of riding the next one.
    - type: Pods
      pods:
        metric:
          name: evadrive_queue_depth
        target:
          type: AverageValue
          averageValue: "16"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
        - type: Pods
          value: 4
          periodSeconds: 30
      selectPolicy: Max
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Percent
          value: 25
          periodSeconds: 60
