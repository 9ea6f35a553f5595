# Optional: the same image as a KServe predictor. The server speaks the KServe v2 gRPC protocol
# (inference.GRPCInferenceService, model name "evadrive"), so no KServe runtime is needed, only
# a custom container. The port is named h2c so that KServe/Knative route HTTP/2 (gRPC) to it.
# RawDeployment mode uses a plain Deployment + HPA (no Knative); drop the annotation for
# Serverless mode. Not part of the default kustomization (needs the KServe CRDs):
#   kubectl apply -n evadrive -f deploy/k8s/kserve/inferenceservice.yaml
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: evadrive
  namespace: evadrive
  annotations:
    serving.kserve.io/deploymentMode: RawDeployment
    serving.kserve.io/autoscalerClass: hpa
    serving.kserve.io/metric: cpu
    serving.kserve.io/targetUtilizationPercentage: "70"
spec:
  predictor:
    minReplicas: 2
    maxReplicas: 20
    terminationGracePeriodSeconds: 30
    securityContext:
      runAsNonRoot: true
      runAsUser: 10001
      runAsGroup: 10001
    containers:
      - name: kserve-container
        image: evadrive-server:0.1.0
        ports:
          - name: h2c
            containerPort: 50051
            protocol: TCP
        env:
          - name: EVADRIVE_ADDR
            value: "0.0.0.0:50051"
          - name: EVADRIVE_METRICS_ADDR
            value: "0.0.0.0:9090"
          - name: EVADRIVE_LOG_JSON
            value: "true"
          - name: EVADRIVE_THREADS
            value: "2"
        resources:
          requests:
            cpu: "2"
            memory: 1Gi
          limits:
            cpu: "2"
            memory: 1Gi
        readinessProbe:
          grpc:
            port: 50051
            service: inference.GRPCInferenceService
          periodSeconds: 5
        livenessProbe:
          grpc:
            port: 50051
          periodSeconds: 10
          failureThreshold: 6
