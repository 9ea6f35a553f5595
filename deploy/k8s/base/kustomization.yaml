# Core objects, no CRDs: Namespace, Deployment, headless Service, HPA, PDB, NetworkPolicy.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: evadrive
labels:
  - pairs:
      app.kubernetes.io/part-of: evadrive
    includeSelectors: false
resources:
  - namespace.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - networkpolicy.yaml
images:
  # Point at your registry: kustomize edit set image evadrive-server=registry.example.com/evadrive-server:0.1.0
  - name: evadrive-server
    newTag: 0.1.0
