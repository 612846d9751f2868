# dev: the smallest HA setup (2 replicas), reflection on (grpcurl), smaller messages and volumes.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: roadcalib-dev

# `bases` rather than `resources: [../../base]`: the kustomize in Debian 12's kubectl (v2.0.3)
# accepts directories only here; newer ones accept it with a deprecation warning.
bases:
  - ../../base

images:
  - name: roadcalib
    newTag: dev

patchesStrategicMerge:
  - deployment-patch.yaml
  - hpa-patch.yaml
  - pvc-patch.yaml
