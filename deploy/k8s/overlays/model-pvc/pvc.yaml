apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: evadrive-models
  namespace: evadrive
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 1Gi
