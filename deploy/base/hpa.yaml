apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: roadcalib
  labels:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: roadcalib
  minReplicas: 2
  maxReplicas: 6
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # Calibration steps run for minutes: scale down slowly so that drains stay rare.
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
