# A large model shipped as its own image (Dockerfile target "model") and copied by an
# initContainer into an emptyDir before the server starts. No shared storage needed; the
# model is versioned and pulled like the server image:
#   docker build -f deploy/Dockerfile --target model --build-arg MODEL_DIR=models/paper \
#     -t registry.example.com/evadrive-model-paper:0.1.0 .
#   kubectl apply -k deploy/k8s/overlays/model-image
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: deployment-patch.yaml
images:
  - name: evadrive-model-paper
    newTag: 0.1.0
