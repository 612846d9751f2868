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
            # Within the 8Gi limit (base's formula): 0.2 + 64 x 0.035 + (4 + 4) x 2.2 x 0.256 =
            # 6.9 GB.
            - name: ROADCALIB_WORKER_THREADS
              value: "4"
            - name: ROADCALIB_LOCATOR_CACHE_ENTRIES
              value: "64"
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 8Gi
