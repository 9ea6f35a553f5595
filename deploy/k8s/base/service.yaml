# Headless: DNS returns one A record per ready pod, so gRPC clients balance per request over
# long-lived HTTP/2 connections themselves:
#   target  dns:///evadrive.evadrive.svc.cluster.local:50051
#   config  {"loadBalancingConfig": [{"round_robin": {}}]}
# A ClusterIP Service would pin each client connection to one pod (kube-proxy balances
# connections, not requests). With a mesh or an L7 proxy see deploy/README.md.
apiVersion: v1
kind: Service
metadata:
  name: evadrive
  labels:
    app.kubernetes.io/name: evadrive
    app.kubernetes.io/component: server
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: evadrive
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
      appProtocol: http
