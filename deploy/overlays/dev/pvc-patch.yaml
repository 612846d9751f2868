apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: roadcalib-registry
spec:
  resources:
    requests:
      storage: 5Gi
