# The registry, shared by every replica: ReadWriteMany (NFS, CephFS, EFS, Azure Files, ...). The
# registry publishes with link() and fsync, which these file systems support. No storageClassName:
# the cluster's default class is used; set one that offers ReadWriteMany where the default does not.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: roadcalib-registry
  labels:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: registry
spec:
  accessModes:
    - ReadWriteMany
  resources:
    requests:
      storage: 20Gi
---
# Site bundles for the batch recalibration (CronJob): /bundles/list.txt names one bundle
# directory a line. Filled by whoever collects the bundles; the job mounts it read-only.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: roadcalib-bundles
  labels:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: bundles
spec:
  accessModes:
    - ReadWriteMany
  resources:
    requests:
      storage: 50Gi
