apiVersion: apps/v1
kind: Deployment
metadata:
  name: evadrive
  labels:
    app.kubernetes.io/name: evadrive
    app.kubernetes.io/component: server
spec:
  # The HPA owns the count once it runs; this is the count before it does.
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: evadrive
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: evadrive
        app.kubernetes.io/component: server
    spec:
      # preStop sleep (5 s) + the drain (requests already admitted finish; at most --max-queue 256
      # of them, i.e. 8 batches of 32: fine while one batch takes under ~3 s) + margin.
      # SIGTERM: health NOT_SERVING -> readiness fails -> no new traffic; exit 0 when drained.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: evadrive
              app.kubernetes.io/component: server
      containers:
        - name: server
          image: evadrive-server
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          env:
            - name: EVADRIVE_ADDR
              value: "0.0.0.0:50051"
            - name: EVADRIVE_METRICS_ADDR
              value: "0.0.0.0:9090"
            - name: EVADRIVE_BACKEND
              value: cpu
            # Engine threads = the CPU limit (rounded up), so a pod never oversubscribes its quota.
            - name: EVADRIVE_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: server
                  resource: limits.cpu
                  divisor: "1"
            - name: EVADRIVE_MAX_BATCH
              value: "32"
            - name: EVADRIVE_MAX_QUEUE
              value: "256"
            - name: EVADRIVE_MAX_QUEUE_DELAY_US
              value: "2000"
            - name: EVADRIVE_LOG_JSON
              value: "true"
            # Unset = the model embedded in the image. The overlays set EVADRIVE_MODEL=/models/<name>.
            # Bearer token for the planning APIs (health and reflection stay open):
            # - name: EVADRIVE_AUTH_TOKEN
            #   valueFrom: {secretKeyRef: {name: evadrive-auth, key: token}}
          resources:
            # requests == limits: Guaranteed QoS; with the kubelet's static CPU manager policy the
            # pod gets whole cores to itself, which CPU-bound batches want.
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 1Gi
          # Model load + warm-up batch: up to 2 minutes before the other probes start.
          startupProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: evadrive.v1.Planner
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            # Keep serving while endpoints and client DNS forget this pod, then SIGTERM drains.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          # No model volume here: the embedded model is served. The overlays add a volume "models"
          # mounted under /models (ConfigMap, PVC, or an emptyDir filled by an initContainer).
