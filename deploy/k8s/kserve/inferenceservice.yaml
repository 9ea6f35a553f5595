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
    automountServiceAccountToken: false
    # As the base Deployment: non-root, seccomp RuntimeDefault (pod), and per container below.
    securityContext:
      runAsNonRoot: true
      runAsUser: 10001
      runAsGroup: 10001
      fsGroup: 10001
      seccompProfile:
        type: RuntimeDefault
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
        # Model load + warm-up batch: up to 2 minutes before the other probes start (as in the
        # base Deployment). Serverless (Knative) mode accepts startupProbe from Knative 1.15 on.
        startupProbe:
          grpc:
            port: 50051
            service: ""
          periodSeconds: 2
          failureThreshold: 60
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
        # Set on the container too: KServe may add its own containers to the pod, and this keeps
        # the server's settings whatever the pod-level defaults become.
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
          runAsGroup: 10001
          allowPrivilegeEscalation: false
          readOnlyRootFilesystem: true
          capabilities:
            drop: ["ALL"]
          seccompProfile:
            type: RuntimeDefault
