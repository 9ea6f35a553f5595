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
              value: /models/paper
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: evadrive-models
            readOnly: true
