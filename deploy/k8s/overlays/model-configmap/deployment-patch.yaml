apiVersion: apps/v1
kind: Deployment
metadata:
  name: evadrive
spec:
  template:
    spec:
      containers:
        - name: server
          env:
            - name: EVADRIVE_MODEL
              value: /models/custom
          volumeMounts:
            - name: models
              mountPath: /models/custom
              readOnly: true
      volumes:
        - name: models
          configMap:
            name: evadrive-model
