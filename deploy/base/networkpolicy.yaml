# Ingress to the server pods on the gRPC port only (from any pod or address); nothing else is open.
# The kubelet's probes come from the node and are not subject to it on common CNIs.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: roadcalib
  labels:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: roadcalib
      app.kubernetes.io/component: server
  policyTypes:
    - Ingress
  ingress:
    - ports:
        - protocol: TCP
          port: 50051
