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
            # Within the 2Gi limit (base's formula): 0.2 + 8 x 0.035 + (2 + 2) x 2.2 x 64 / 1024
            # + (2 + 2) x 0.15 = 1.6 GiB. 64 MiB is a 4 M point scan.
            - name: ROADCALIB_MAX_MESSAGE_MB
              value: "64"
            - name: ROADCALIB_LOCATOR_CACHE_ENTRIES
              value: "8"
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 2Gi
