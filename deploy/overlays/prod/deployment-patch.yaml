apiVersion: apps/v1
kind: Deployment
metadata:
  name: roadcalib
spec:
  replicas: 3
  template:
    spec:
      containers:
        - name: server
          env:
            # Within the 8Gi limit (base's formula): 0.2 + 48 x 0.035 + (4 + 4) x 2.2 x 256 /
            # 1024 + (4 + 2) x 0.15 = 7.2 GiB.
            - name: ROADCALIB_WORKER_THREADS
              value: "4"
            - name: ROADCALIB_LOCATOR_CACHE_ENTRIES
              value: "48"
            - name: ROADCALIB_MAX_QUEUED_STEPS
              value: "4"
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 8Gi
