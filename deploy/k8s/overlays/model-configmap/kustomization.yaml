# A small model from a ConfigMap. A ConfigMap holds at most 1 MiB in all, so this fits models
# like models/tiny (~155 KB) but NOT models/paper (~16 MB): use model-image or model-pvc for it.
# Create the ConfigMap first (binary files go to binaryData):
#   kubectl create namespace evadrive
#   kubectl -n evadrive create configmap evadrive-model --from-file=models/tiny/
#   kubectl apply -k deploy/k8s/overlays/model-configmap
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: deployment-patch.yaml
