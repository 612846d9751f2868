apiVersion: apps/v1
kind: Deployment
metadata:
  name: roadcalib
spec:
  replicas: 2
  template:
    spec:
      containers:
        - name: server
          imagePullPolicy: Always
          env:
            - name: ROADCALIB_REFLECTION
              value: "true"
            # Within the 2Gi limit (base's formula): 0.2 + 8 x 0.035 + (2 + 2) x 2.2 x 0.128 =
            # 1.6 GB.
            - name: ROADCALIB_MAX_MESSAGE_MB
              value: "128"
            - name: ROADCALIB_MAX_QUEUED_STEPS
              value: "2"
            - name: ROADCALIB_LOCATOR_CACHE_ENTRIES
              value: "8"
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 2Gi
