# Models from a PersistentVolumeClaim (any size). Copy the model folder onto the volume once,
# e.g. with a throwaway pod, then:  kubectl apply -k deploy/k8s/overlays/model-pvc
# ReadOnlyMany lets replicas on different nodes share it (NFS, CephFS, EFS, Filestore...);
# with a ReadWriteOnce-only storage class all replicas must share one node: prefer model-image.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
  - pvc.yaml
patches:
  - path: deployment-patch.yaml
