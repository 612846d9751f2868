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
            - name: ROADCALIB_MAX_MESSAGE_MB
              value: "256"
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 2Gi
