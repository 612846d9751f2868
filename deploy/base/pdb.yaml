apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: roadcalib
  labels:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: server
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: roadcalib
      app.kubernetes.io/component: server
