apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: roadcalib
spec:
  minReplicas: 2
  maxReplicas: 3
