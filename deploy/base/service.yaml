# ClusterIP service. gRPC keeps one HTTP/2 connection per channel, so kube-proxy balances
# connections, not calls: clients with many calls should open several channels, or use a
# headless service with round_robin, or a mesh.
apiVersion: v1
kind: Service
metadata:
  name: roadcalib
  labels:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: roadcalib
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
