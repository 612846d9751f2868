# prod: 3 replicas and up, a pinned image from the registry, larger requests and volume.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: roadcalib

# See ../dev/kustomization.yaml for why `bases`.
bases:
  - ../../base

images:
  - name: roadcalib
    newName: registry.example.com/roadcalib/roadcalib
    newTag: 0.1.0

patchesStrategicMerge:
  - deployment-patch.yaml
  - hpa-patch.yaml
  - pvc-patch.yaml
