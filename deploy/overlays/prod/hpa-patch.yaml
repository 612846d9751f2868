apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: roadcalib
spec:
  minReplicas: 3
  maxReplicas: 12
