apiVersion: apps/v1
kind: Deployment
metadata:
  name: evadrive
spec:
  template:
    spec:
      # The paper model computes a K=4 scene in ~0.21 s on 2 cores (tests/deploy/test_kube_play.py
      # measures it in this pod): a full queue (--max-queue 256, 8 batches of 32) drains in ~55 s,
      # past the base's 30 s, and SIGKILL would drop admitted requests. 5 s preStop + that drain,
      # with room for slower cores (deploy/README.md: grace >= 5 s + (max-queue / max-batch) x
      # batch time).
      terminationGracePeriodSeconds: 120
      initContainers:
        - name: model
          image: evadrive-model-paper
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c", "cp -R /model/. /models/paper/"]
          resources:
            requests:
              cpu: 100m
              memory: 32Mi
            limits:
              cpu: 500m
              memory: 64Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models/paper
      containers:
        - name: server
          env:
            - name: EVADRIVE_MODEL
              value: /models/paper
          volumeMounts:
            - name: models
              mountPath: /models/paper
              readOnly: true
          resources:
            # The paper model: weights ~16 MB, activations for a batch of 32 a few hundred MB.
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 2Gi
      volumes:
        - name: models
          emptyDir:
            sizeLimit: 256Mi
