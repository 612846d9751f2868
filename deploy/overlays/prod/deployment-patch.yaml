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
            - name: ROADCALIB_WORKER_THREADS
              value: "4"
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 8Gi
