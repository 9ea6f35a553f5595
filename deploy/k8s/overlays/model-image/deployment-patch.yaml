apiVersion: apps/v1
kind: Deployment
metadata:
  name: evadrive
spec:
  template:
    spec:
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
